// Normal estimation throughput and peak memory on a large generated scan:
//   bench_normals [points=5000000] [shape=bumpy-torus] [k=16]
// Prints the stage times, points per second and the peak resident memory of the process.
#include <time.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "specstream/core/memory.hpp"
#include "specstream/normals/normals.hpp"
#include "specstream/synth/generate.hpp"

using namespace specstream;

int main(int argc, char** argv) {
  synth::GenerateParams g;
  g.points = argc > 1 ? std::strtoull(argv[1], nullptr, 10) : 5000000;
  g.shape = synth::parse_shape(argc > 2 ? argv[2] : "bumpy-torus").value();
  g.noise = 0.0005;
  normals::NormalParams p;
  if (argc > 3) p.k = static_cast<uint32_t>(std::atoi(argv[3]));
  auto pts = synth::generate(g);
  const uint64_t before = read_memory_use().rss;
  // CPU time too: on a shared machine the wall clock says little.
  auto cpu = [] {
    timespec ts;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
  };
  const double c0 = cpu();
  const auto t0 = std::chrono::steady_clock::now();
  normals::NormalStats s;
  normals::estimate_normals(pts, p, s);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const double cpu_secs = cpu() - c0;
  const MemoryUse m = read_memory_use();
  std::printf("CPU time %.2f s (%.2f M points per CPU second)\n", cpu_secs,
              g.points / cpu_secs / 1e6);
  std::printf("%llu points (%s), k=%u: %.2f s total (index %.2f, kNN+PCA %.2f, orient %.2f), "
              "%.2f M points/s\n",
              static_cast<unsigned long long>(g.points), std::string(synth::shape_name(g.shape)).c_str(),
              p.k, secs, s.knn_seconds, s.pca_seconds, s.orient_seconds, g.points / secs / 1e6);
  std::printf("peak RSS %.1f MiB (points alone %.1f MiB, RSS before estimation %.1f MiB); "
              "components %llu, unconfident %llu, degenerate %llu\n",
              m.peak_rss / 1048576.0, pts.size() * sizeof(Point) / 1048576.0, before / 1048576.0,
              static_cast<unsigned long long>(s.components),
              static_cast<unsigned long long>(s.unconfident),
              static_cast<unsigned long long>(s.degenerate));
}
