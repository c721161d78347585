// Figures for out-of-core normals (run by scripts/bench-normals.sh, or by hand):
//   bench_normals_ooc accuracy SHAPE POINTS SIGMA K [BLOCK_POINTS]
//       generated surface, sigma relative to the diagonal, positions only -> out-of-core
//       normals -> angle to the exact normals: one line "shape points sigma k median p95
//       outward% unconfident blocks pieces seconds"
//   bench_normals_ooc make-store SHAPE POINTS SIGMA DIR
//       a positions-only store of a generated scan, streamed (bounded memory)
//   bench_normals_ooc reference FILE K
//       a point file that ships with normals: positions only -> out-of-core normals -> angle to
//       the shipped normal of the same point: "name points median p95 same% components
//       unconfident"
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <string>

#include "specstream/io/point_stream.hpp"
#include "specstream/normals/knn.hpp"
#include "specstream/normals/out_of_core.hpp"
#include "specstream/store/store.hpp"
#include "specstream/synth/generate.hpp"

using namespace specstream;
namespace fs = std::filesystem;

namespace {

double angle_deg(const float* a, const double* b, bool unsigned_angle) {
  double d = 0, la = 0, lb = 0;
  for (int k = 0; k < 3; ++k) {
    d += a[k] * b[k];
    la += double(a[k]) * a[k];
    lb += b[k] * b[k];
  }
  d /= std::sqrt(la * lb);
  if (unsigned_angle) d = std::fabs(d);
  return std::acos(std::clamp(d, -1.0, 1.0)) * 180.0 / M_PI;
}

std::vector<Point> read_store(const std::string& dir) {
  store::StoreReader r(dir);
  std::vector<Point> pts;
  r.for_each_chunk([&](const store::ChunkView& v) { pts.insert(pts.end(), v.points, v.points + v.size); });
  return pts;
}

double quantile(std::vector<double>& v, double q) {
  const size_t i = std::min(v.size() - 1, size_t(q * v.size()));
  std::nth_element(v.begin(), v.begin() + i, v.end());
  return v[i];
}

fs::path scratch() {
  const fs::path d = fs::temp_directory_path() / ("bench-normals-ooc-" + std::to_string(getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

int accuracy(int argc, char** argv) {
  if (argc < 6) return 2;
  synth::GenerateParams g;
  g.shape = synth::parse_shape(argv[2]).value();
  g.points = std::strtoull(argv[3], nullptr, 10);
  g.noise = std::atof(argv[4]);
  normals::OutOfCoreParams p;
  p.normals.k = static_cast<uint32_t>(std::atoi(argv[5]));
  if (argc > 6) p.block_points = static_cast<uint32_t>(std::atoi(argv[6]));
  const fs::path dir = scratch();
  {
    store::StoreWriter w((dir / "in.store").string(), 0);
    synth::generate(g, [&](std::span<const Point> b) { w.append(b.data(), b.size()); });
    w.commit();
  }
  const auto t0 = std::chrono::steady_clock::now();
  const normals::OutOfCoreStats st =
      normals::estimate_normals_store((dir / "in.store").string(), (dir / "out.store").string(), p);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const auto surface = synth::make_true_surface(g);
  const std::vector<Point> pts = read_store((dir / "out.store").string());
  std::vector<double> err(pts.size());
  uint64_t outward = 0;
  for (size_t i = 0; i < pts.size(); ++i) {
    const synth::Vec3 e = surface->closest({pts[i].p[0], pts[i].p[1], pts[i].p[2]}).normal;
    err[i] = angle_deg(pts[i].n, e.data(), true);
    if (angle_deg(pts[i].n, e.data(), false) < 90) ++outward;
  }
  const double med = quantile(err, 0.5), p95 = quantile(err, 0.95);
  std::printf("%s %llu %g %u %.3f %.3f %.4f %llu %u %llu %.2f\n", argv[2],
              (unsigned long long)pts.size(), g.noise, p.normals.k, med, p95,
              100.0 * outward / pts.size(), (unsigned long long)st.normals.unconfident, st.blocks,
              (unsigned long long)st.pieces, secs);
  fs::remove_all(dir);
  return 0;
}

int make_store(int argc, char** argv) {
  if (argc < 6) return 2;
  synth::GenerateParams g;
  g.shape = synth::parse_shape(argv[2]).value();
  g.points = std::strtoull(argv[3], nullptr, 10);
  g.noise = std::atof(argv[4]);
  store::StoreWriter w(argv[5], 0);
  synth::generate(g, [&](std::span<const Point> b) { w.append(b.data(), b.size()); });
  w.commit();
  return 0;
}

int reference(int argc, char** argv) {
  if (argc < 4) return 2;
  const std::string file = argv[2];
  auto reader = io::open_point_reader(file);
  std::vector<Point> ref, batch(65536);
  while (size_t n = reader->read(batch.data(), batch.size()))
    ref.insert(ref.end(), batch.begin(), batch.begin() + n);
  const fs::path dir = scratch();
  {
    store::StoreWriter w((dir / "in.store").string(), 0);
    w.append(ref.data(), ref.size());
    w.commit();
  }
  normals::OutOfCoreParams p;
  p.normals.k = static_cast<uint32_t>(std::atoi(argv[3]));
  const normals::OutOfCoreStats st =
      normals::estimate_normals_store((dir / "in.store").string(), (dir / "out.store").string(), p);
  const std::vector<Point> pts = read_store((dir / "out.store").string());
  // The output is in BSP order: match every point to the nearest input point (the same point,
  // up to the store's position rounding).
  const normals::KnnIndex index(ref);
  std::vector<double> err(pts.size());
  uint64_t same = 0;
  for (size_t i = 0; i < pts.size(); ++i) {
    uint32_t j = 0;
    double d2 = 0;
    index.query(pts[i].p, 1, 0, &j, &d2);
    const double r[3] = {ref[j].n[0], ref[j].n[1], ref[j].n[2]};
    err[i] = angle_deg(pts[i].n, r, true);
    if (angle_deg(pts[i].n, r, false) < 90) ++same;
  }
  const double med = quantile(err, 0.5), p95 = quantile(err, 0.95);
  std::printf("%s %zu %.3f %.3f %.2f %llu %llu\n", fs::path(file).filename().c_str(), pts.size(),
              med, p95, 100.0 * same / pts.size(), (unsigned long long)st.normals.components,
              (unsigned long long)st.normals.unconfident);
  fs::remove_all(dir);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  const std::string mode = argc > 1 ? argv[1] : "";
  int rc = 2;
  if (mode == "accuracy") rc = accuracy(argc, argv);
  if (mode == "make-store") rc = make_store(argc, argv);
  if (mode == "reference") rc = reference(argc, argv);
  if (rc == 2)
    std::fprintf(stderr,
                 "usage: bench_normals_ooc accuracy SHAPE POINTS SIGMA K [BLOCK_POINTS]\n"
                 "       bench_normals_ooc make-store SHAPE POINTS SIGMA DIR\n"
                 "       bench_normals_ooc reference FILE K\n");
  return rc;
}
