// Throughput of the PLY writer and reader on a generated cloud (not a test: run by hand).
//   bench_io [points=5000000] [path=./bench_io.ply]
// Writes binary PLY (double positions, float normals) in batches with our writer, reads it
// back, then does the same for ascii PLY on a tenth of the points; prints points/s and the
// peak resident memory, which stays near the batch and buffer sizes whatever the point count.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include <unistd.h>

#include "specstream/core/memory.hpp"
#include "specstream/io/point_stream.hpp"

using namespace specstream;

namespace {

double now() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

void fill_batch(std::vector<Point>& b, uint64_t first) {
  for (size_t i = 0; i < b.size(); ++i) {
    const double t = double(first + i);
    Point& q = b[i];
    q.p[0] = std::sin(t * 1e-3) * 10, q.p[1] = std::cos(t * 7e-4) * 10, q.p[2] = t * 1e-6;
    q.n[0] = 0, q.n[1] = 0.6f, q.n[2] = 0.8f;
  }
}

void run(const std::string& path, uint64_t count, bool ascii) {
  std::vector<Point> batch(65536);
  io::WriteOptions o;
  o.ascii = ascii;
  o.attributes = kAttrNormal;
  double t0 = now();
  auto w = io::create_point_writer(path, o, count);
  for (uint64_t done = 0; done < count;) {
    batch.resize(std::min<uint64_t>(65536, count - done));
    fill_batch(batch, done);
    w->write(batch.data(), batch.size());
    done += batch.size();
  }
  const double tb = now() - t0;
  w->commit();
  const double tw = now() - t0;
  batch.resize(65536);
  t0 = now();
  auto r = io::open_point_reader(path);
  uint64_t n = 0;
  double sum = 0;
  while (size_t k = r->read(batch.data(), batch.size())) {
    n += k;
    sum += batch[0].p[0];
  }
  const double tr = now() - t0;
  std::printf("%s PLY, %llu points (%.0f MB): write %.2f s = %.1f M points/s (incl. fsync), "
              "of which encode+write(2) %.2f s = %.1f M points/s; "
              "read %.2f s = %.1f M points/s (check %g)\n",
              ascii ? "ascii " : "binary", (unsigned long long)n,
              double(fileio::file_size(path)) / 1e6, tw, count / tw / 1e6, tb, count / tb / 1e6, tr, n / tr / 1e6, sum);
  ::unlink(path.c_str());
}

}  // namespace

int main(int argc, char** argv) {
  const uint64_t count = argc > 1 ? std::strtoull(argv[1], nullptr, 10) : 5000000;
  const std::string path = argc > 2 ? argv[2] : "bench_io.ply";
  run(path, count, false);
  run(path, count / 10, true);
  std::printf("peak RSS %.1f MB\n", double(read_memory_use().peak_rss) / 1e6);
}
