// Peer driver for the benchmark in docs/benchmarks/peers.md: runs one point-set smoothing or
// simplification algorithm of the peer library on a PLY with normals and writes the result as
// PLY, printing the wall time of the algorithm alone (reading and writing excluded), so the
// script can set it beside the specstream command on the same input.
//   cgal_peer ALGO IN.ply OUT.ply [--k N] [--target N] [--iterations N] [--sharpness DEG]
//   ALGO: jet_smooth | bilateral | grid | hierarchy | wlop
#include <CGAL/Exact_predicates_inexact_constructions_kernel.h>
#include <CGAL/IO/read_points.h>
#include <CGAL/IO/write_ply_points.h>
#include <CGAL/IO/read_ply_points.h>
#include <CGAL/bilateral_smooth_point_set.h>
#include <CGAL/grid_simplify_point_set.h>
#include <CGAL/hierarchy_simplify_point_set.h>
#include <CGAL/jet_estimate_normals.h>
#include <CGAL/jet_smooth_point_set.h>
#include <CGAL/property_map.h>
#include <CGAL/tags.h>
#include <CGAL/wlop_simplify_and_regularize_point_set.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <string>
#include <utility>
#include <vector>

using Kernel = CGAL::Exact_predicates_inexact_constructions_kernel;
using Point3 = Kernel::Point_3;
using Vector3 = Kernel::Vector_3;
using PointNormal = std::pair<Point3, Vector3>;
using PointMap = CGAL::First_of_pair_property_map<PointNormal>;
using NormalMap = CGAL::Second_of_pair_property_map<PointNormal>;
using Concurrency = CGAL::Parallel_if_available_tag;
using Clock = std::chrono::steady_clock;

namespace {

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

[[noreturn]] void usage() {
  std::fprintf(stderr,
               "usage: cgal_peer jet_smooth|bilateral|grid|hierarchy|wlop IN.ply OUT.ply "
               "[--k N] [--target N] [--iterations N] [--sharpness DEG] [--no-normals]\n");
  std::exit(2);
}

// Bounding-box diagonal: the scale from which cell sizes are bisected.
double diagonal(const std::vector<PointNormal>& pts) {
  double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
  for (const auto& pn : pts)
    for (int i = 0; i < 3; ++i) {
      lo[i] = std::min(lo[i], pn.first[i]);
      hi[i] = std::max(hi[i], pn.first[i]);
    }
  return std::sqrt((hi[0] - lo[0]) * (hi[0] - lo[0]) + (hi[1] - lo[1]) * (hi[1] - lo[1]) +
                   (hi[2] - lo[2]) * (hi[2] - lo[2]));
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 4) usage();
  const std::string algo = argv[1], in = argv[2], out = argv[3];
  unsigned k = 24, iterations = 3;
  long target = 0;
  double sharpness = 25.0;
  bool reestimate_normals = true;
  for (int i = 4; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> const char* {
      if (i + 1 >= argc) usage();
      return argv[++i];
    };
    if (a == "--k") k = unsigned(std::atoi(next()));
    else if (a == "--target") target = std::atol(next());
    else if (a == "--iterations") iterations = unsigned(std::atoi(next()));
    else if (a == "--sharpness") sharpness = std::atof(next());
    else if (a == "--no-normals") reestimate_normals = false;
    else usage();
  }

  std::vector<PointNormal> pts;
  if (!CGAL::IO::read_points(in, std::back_inserter(pts),
                             CGAL::parameters::point_map(PointMap()).normal_map(NormalMap()))) {
    std::fprintf(stderr, "cgal_peer: cannot read %s\n", in.c_str());
    return 1;
  }
  const std::size_t n_in = pts.size();
  double t_algo = 0, t_normals = 0;
  int probes = 0;

  if (algo == "jet_smooth") {
    const auto t0 = Clock::now();
    CGAL::jet_smooth_point_set<Concurrency>(pts, k, CGAL::parameters::point_map(PointMap()));
    t_algo = seconds_since(t0);
    // Smoothing moves points but keeps their old normals; re-estimate them (oriented like the
    // input normal) so the normal error measures the smoothed surface, not the input's.
    if (reestimate_normals) {
      std::vector<Vector3> old(pts.size());
      for (std::size_t i = 0; i < pts.size(); ++i) old[i] = pts[i].second;
      const auto t1 = Clock::now();
      CGAL::jet_estimate_normals<Concurrency>(
          pts, k, CGAL::parameters::point_map(PointMap()).normal_map(NormalMap()));
      for (std::size_t i = 0; i < pts.size(); ++i)
        if (pts[i].second * old[i] < 0) pts[i].second = -pts[i].second;
      t_normals = seconds_since(t1);
    }
  } else if (algo == "bilateral") {
    const auto t0 = Clock::now();
    for (unsigned it = 0; it < iterations; ++it)
      CGAL::bilateral_smooth_point_set<Concurrency>(
          pts, k,
          CGAL::parameters::point_map(PointMap()).normal_map(NormalMap()).sharpness_angle(
              sharpness));
    t_algo = seconds_since(t0);
  } else if (algo == "grid" || algo == "hierarchy") {
    if (target <= 0) usage();
    // Bisection on the cell size (grid) or the cluster size (hierarchy) for a count within 1%
    // of the target; each probe runs on a fresh copy. Only the last (chosen) run is timed as
    // "algorithm"; the total search time is reported separately.
    const auto t_search0 = Clock::now();
    std::vector<PointNormal> best;
    double best_err = 1e300;
    const auto run = [&](double param, std::vector<PointNormal>& work) {
      work = pts;
      std::vector<PointNormal>::iterator end;
      if (algo == "grid") {
        end = CGAL::grid_simplify_point_set(work, param, CGAL::parameters::point_map(PointMap()));
      } else {
        end = CGAL::hierarchy_simplify_point_set(
            work, CGAL::parameters::point_map(PointMap())
                      .size(static_cast<unsigned>(param))
                      .maximum_variation(1.0 / 3.0));
      }
      work.erase(end, work.end());
      return static_cast<long>(work.size());
    };
    double lo, hi, chosen = 0;
    if (algo == "grid") {
      const double d = diagonal(pts);
      lo = d * 1e-5;
      hi = d * 0.1;
    } else {
      lo = 1;
      hi = 1000;
    }
    std::vector<PointNormal> work;
    // Hierarchy's count falls roughly as 1 / size, so its integer size is first guessed from
    // that (clusters end up at about 1.45x the count ratio, as measured) and then stepped
    // proportionally inside the bracket; the search is out of the algorithm time anyway, this
    // only keeps a probe of many seconds from being repeated ten times.
    double guess = algo == "hierarchy" ? std::round(1.45 * double(n_in) / double(target)) : 0;
    for (probes = 0; probes < 40; ++probes) {
      double mid = algo == "grid" ? std::sqrt(lo * hi) : std::floor((lo + hi) / 2);
      if (algo == "hierarchy" && guess > lo && guess < hi) mid = guess;
      const long got = run(mid, work);
      const double err = std::abs(double(got - target)) / double(target);
      if (err < best_err) {
        best_err = err;
        best.swap(work);
        chosen = mid;
      }
      if (err <= 0.01) break;
      if (got > target) lo = mid; else hi = mid;  // larger cells / clusters -> fewer points
      if (algo == "hierarchy") {
        guess = std::round(mid * double(got) / double(target));
        if (guess == mid) guess += got > target ? 1 : -1;
      }
      if (algo == "hierarchy" && hi - lo <= 1) break;
    }
    const double t_search = seconds_since(t_search0);
    const auto t0 = Clock::now();
    run(chosen, work);  // the timed run at the chosen parameter
    t_algo = seconds_since(t0);
    pts.swap(best);
    std::printf("param %.9g probes %d search_seconds %.3f\n", chosen, probes + 1, t_search);
  } else if (algo == "wlop") {
    if (target <= 0) usage();
    // WLOP keeps exactly select_percentage of the input as its sample, so the target count is
    // met without a search. Neighbour radius and iteration count stay at CGAL's defaults (8x
    // the average 6-neighbour spacing, 35 iterations; the radius estimate is in the timed
    // part, as a user calling with defaults pays for it). It outputs positions only.
    const double percentage = 100.0 * double(target) / double(n_in);
    std::vector<Point3> sample;
    const auto t0 = Clock::now();
    CGAL::wlop_simplify_and_regularize_point_set<Concurrency>(
        pts, std::back_inserter(sample),
        CGAL::parameters::point_map(PointMap()).select_percentage(percentage));
    t_algo = seconds_since(t0);
    std::ofstream os(out, std::ios::binary);
    CGAL::IO::set_binary_mode(os);
    if (!CGAL::IO::write_PLY(os, sample)) {
      std::fprintf(stderr, "cgal_peer: cannot write %s\n", out.c_str());
      return 1;
    }
    std::printf("param %.9g probes 1 search_seconds 0\n", percentage);
    std::printf("algo %s points_in %zu points_out %zu seconds %.3f normal_seconds 0\n",
                algo.c_str(), n_in, sample.size(), t_algo);
    return 0;
  } else {
    usage();
  }

  std::ofstream os(out, std::ios::binary);
  CGAL::IO::set_binary_mode(os);
  if (!CGAL::IO::write_PLY(os, pts,
                           CGAL::parameters::point_map(PointMap()).normal_map(NormalMap()))) {
    std::fprintf(stderr, "cgal_peer: cannot write %s\n", out.c_str());
    return 1;
  }
  std::printf("algo %s points_in %zu points_out %zu seconds %.3f normal_seconds %.3f\n",
              algo.c_str(), n_in, pts.size(), t_algo, t_normals);
  return 0;
}
