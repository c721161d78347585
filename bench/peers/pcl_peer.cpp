// Peer driver for the benchmark in docs/benchmarks/peers.md: runs the point-cloud library's
// moving-least-squares smoothing or voxel-grid down-sampling on a PLY with normals and writes the
// result as PLY, printing the wall time of the algorithm alone (reading and writing excluded).
//   pcl_peer mls IN.ply OUT.ply --radius-spacings K [--order N] [--threads N]
//   pcl_peer voxel IN.ply OUT.ply --target N
//   pcl_peer spacing IN.ply
// The PLY reader and writer are local: the library's PLY reader maps `double` coordinates (what
// specstream writes) onto float point fields only by type, so it would drop them.
#include <pcl/filters/voxel_grid.h>
#include <pcl/kdtree/kdtree_flann.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/search/kdtree.h>
#include <pcl/surface/mls.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

using Clock = std::chrono::steady_clock;

namespace {

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

[[noreturn]] void usage() {
  std::fprintf(stderr,
               "usage: pcl_peer mls IN.ply OUT.ply --radius-spacings K [--order N] [--threads N]\n"
               "       pcl_peer voxel IN.ply OUT.ply --target N\n"
               "       pcl_peer spacing IN.ply\n");
  std::exit(2);
}

// Positions in double (the input's precision), normals in float.
struct Cloud {
  std::vector<double> xyz;
  std::vector<float> nrm;
  std::size_t size() const { return xyz.size() / 3; }
};

std::size_t type_size(const std::string& t) {
  if (t == "char" || t == "uchar" || t == "int8" || t == "uint8") return 1;
  if (t == "short" || t == "ushort" || t == "int16" || t == "uint16") return 2;
  if (t == "int" || t == "uint" || t == "float" || t == "int32" || t == "uint32" ||
      t == "float32")
    return 4;
  if (t == "double" || t == "float64") return 8;
  throw std::runtime_error("unsupported PLY type " + t);
}

// Binary little-endian PLY with one vertex element: x y z and optionally nx ny nz, as float or
// double; other vertex properties are skipped.
Cloud read_ply(const std::string& path) {
  std::ifstream is(path, std::ios::binary);
  if (!is) throw std::runtime_error("cannot open " + path);
  std::string line;
  std::size_t count = 0, stride = 0;
  struct Prop {
    std::size_t offset;
    bool is_double;
  };
  Prop props[6] = {};
  bool have[6] = {};
  const char* names[6] = {"x", "y", "z", "nx", "ny", "nz"};
  bool in_vertex = false, binary = false;
  while (std::getline(is, line)) {
    std::istringstream ls(line);
    std::string word;
    ls >> word;
    if (word == "format") {
      std::string f;
      ls >> f;
      binary = f == "binary_little_endian";
    } else if (word == "element") {
      std::string name;
      ls >> name >> count;
      in_vertex = name == "vertex";
      if (!in_vertex) throw std::runtime_error("only a vertex element is supported");
    } else if (word == "property" && in_vertex) {
      std::string type, name;
      ls >> type >> name;
      if (type == "list") throw std::runtime_error("list properties are not supported");
      for (int i = 0; i < 6; ++i)
        if (name == names[i]) {
          props[i] = {stride, type == "double" || type == "float64"};
          have[i] = true;
          if (type_size(type) != 4 && type_size(type) != 8)
            throw std::runtime_error("coordinate type " + type);
        }
      stride += type_size(type);
    } else if (word == "end_header") {
      break;
    }
  }
  if (!binary) throw std::runtime_error(path + ": only binary_little_endian PLY is supported");
  if (!have[0] || !have[1] || !have[2]) throw std::runtime_error(path + ": no x y z");
  const bool normals = have[3] && have[4] && have[5];
  std::vector<char> buf(count * stride);
  is.read(buf.data(), std::streamsize(buf.size()));
  if (std::size_t(is.gcount()) != buf.size()) throw std::runtime_error(path + ": truncated");
  Cloud c;
  c.xyz.resize(count * 3);
  c.nrm.assign(count * 3, 0.0f);
  auto get = [&](const char* rec, const Prop& p) {
    if (p.is_double) {
      double v;
      std::memcpy(&v, rec + p.offset, 8);
      return v;
    }
    float v;
    std::memcpy(&v, rec + p.offset, 4);
    return double(v);
  };
  for (std::size_t i = 0; i < count; ++i) {
    const char* rec = buf.data() + i * stride;
    for (int a = 0; a < 3; ++a) c.xyz[3 * i + a] = get(rec, props[a]);
    if (normals)
      for (int a = 0; a < 3; ++a) c.nrm[3 * i + a] = float(get(rec, props[3 + a]));
  }
  return c;
}

void write_ply(const std::string& path, const Cloud& c) {
  std::ofstream os(path, std::ios::binary);
  os << "ply\nformat binary_little_endian 1.0\ncomment pcl_peer\nelement vertex " << c.size()
     << "\nproperty double x\nproperty double y\nproperty double z\n"
        "property float nx\nproperty float ny\nproperty float nz\nend_header\n";
  std::vector<char> buf(c.size() * 36);
  for (std::size_t i = 0; i < c.size(); ++i) {
    std::memcpy(buf.data() + 36 * i, &c.xyz[3 * i], 24);
    std::memcpy(buf.data() + 36 * i + 24, &c.nrm[3 * i], 12);
  }
  os.write(buf.data(), std::streamsize(buf.size()));
  if (!os) throw std::runtime_error("cannot write " + path);
}

// The library works in float; points are shifted to the bounding-box centre first so the float
// rounding is relative to the object's size, not to its distance from the origin (the shift is
// undone on output).
struct Shift {
  double c[3] = {0, 0, 0};
};

Shift centre(const Cloud& c) {
  double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
  for (std::size_t i = 0; i < c.size(); ++i)
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min(lo[a], c.xyz[3 * i + a]);
      hi[a] = std::max(hi[a], c.xyz[3 * i + a]);
    }
  Shift s;
  for (int a = 0; a < 3; ++a) s.c[a] = 0.5 * (lo[a] + hi[a]);
  return s;
}

pcl::PointCloud<pcl::PointXYZ>::Ptr to_xyz(const Cloud& c, const Shift& s) {
  pcl::PointCloud<pcl::PointXYZ>::Ptr out(new pcl::PointCloud<pcl::PointXYZ>);
  out->resize(c.size());
  for (std::size_t i = 0; i < c.size(); ++i) {
    auto& p = (*out)[i];
    p.x = float(c.xyz[3 * i] - s.c[0]);
    p.y = float(c.xyz[3 * i + 1] - s.c[1]);
    p.z = float(c.xyz[3 * i + 2] - s.c[2]);
  }
  return out;
}

pcl::PointCloud<pcl::PointNormal>::Ptr to_pn(const Cloud& c, const Shift& s) {
  pcl::PointCloud<pcl::PointNormal>::Ptr out(new pcl::PointCloud<pcl::PointNormal>);
  out->resize(c.size());
  for (std::size_t i = 0; i < c.size(); ++i) {
    auto& p = (*out)[i];
    p.x = float(c.xyz[3 * i] - s.c[0]);
    p.y = float(c.xyz[3 * i + 1] - s.c[1]);
    p.z = float(c.xyz[3 * i + 2] - s.c[2]);
    p.normal_x = c.nrm[3 * i];
    p.normal_y = c.nrm[3 * i + 1];
    p.normal_z = c.nrm[3 * i + 2];
    p.curvature = 0;
  }
  return out;
}

// Mean point spacing as sqrt(surface area per point), the definition specstream's `Ns` lengths
// use: for points spread over a surface at density rho, the k nearest neighbours fill a disc of
// radius r_k with pi r_k^2 rho ~ k, so 1/sqrt(rho) ~ r_k sqrt(pi / k). Measured at 10,000
// evenly strided points with k = 8 (r_8: the distance to the 8th neighbour). Also reports the
// mean nearest-neighbour distance (the "cloud resolution" of the library's tutorials).
void estimate_spacing(const pcl::PointCloud<pcl::PointXYZ>::Ptr& cloud, double& spacing,
                      double& nn_mean) {
  pcl::KdTreeFLANN<pcl::PointXYZ> tree;
  tree.setInputCloud(cloud);
  const std::size_t n = cloud->size(), samples = std::min<std::size_t>(10000, n);
  const int k = 8;
  std::vector<int> idx(k + 1);
  std::vector<float> d2(k + 1);
  double sum_rk = 0, sum_nn = 0;
  for (std::size_t s = 0; s < samples; ++s) {
    const std::size_t i = s * n / samples;
    tree.nearestKSearch((*cloud)[i], k + 1, idx, d2);  // the first hit is the point itself
    sum_rk += std::sqrt(double(d2[k]));
    sum_nn += std::sqrt(double(d2[1]));
  }
  spacing = sum_rk / double(samples) * std::sqrt(M_PI / k);
  nn_mean = sum_nn / double(samples);
}

}  // namespace

int main(int argc, char** argv) try {
  if (argc < 3) usage();
  const std::string algo = argv[1], in = argv[2];
  std::string out;
  int first_opt = 3;
  if (algo != "spacing") {
    if (argc < 4) usage();
    out = argv[3];
    first_opt = 4;
  }
  double radius_spacings = 3;
  int order = 2, threads = 2;
  long target = 0;
  for (int i = first_opt; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> const char* {
      if (i + 1 >= argc) usage();
      return argv[++i];
    };
    if (a == "--radius-spacings") radius_spacings = std::atof(next());
    else if (a == "--order") order = std::atoi(next());
    else if (a == "--threads") threads = std::atoi(next());
    else if (a == "--target") target = std::atol(next());
    else usage();
  }

  const Cloud input = read_ply(in);
  const Shift shift = centre(input);
  const std::size_t n_in = input.size();
  Cloud result;
  double t_algo = 0;

  if (algo == "spacing") {
    double spacing, nn;
    estimate_spacing(to_xyz(input, shift), spacing, nn);
    std::printf("points %zu spacing %.9g nn_mean %.9g\n", n_in, spacing, nn);
    return 0;
  }

  if (algo == "mls") {
    const auto xyz = to_xyz(input, shift);
    double spacing, nn;
    const auto ts = Clock::now();
    estimate_spacing(xyz, spacing, nn);
    const double t_spacing = seconds_since(ts);
    const double radius = radius_spacings * spacing;
    // The library's documented usage (its "smoothing and normal estimation based on polynomial
    // reconstruction" tutorial): a k-d tree search, second-order polynomial, normals computed,
    // no upsampling, so every point is projected onto its local MLS surface. The Gaussian
    // weight keeps its default (sigma^2 = radius^2).
    pcl::PointCloud<pcl::PointNormal> smoothed;
    const auto t0 = Clock::now();
    pcl::MovingLeastSquares<pcl::PointXYZ, pcl::PointNormal> mls;
    pcl::search::KdTree<pcl::PointXYZ>::Ptr tree(new pcl::search::KdTree<pcl::PointXYZ>);
    mls.setInputCloud(xyz);
    mls.setSearchMethod(tree);
    mls.setComputeNormals(true);
    mls.setPolynomialOrder(order);
    mls.setSearchRadius(radius);
    mls.setNumberOfThreads(unsigned(threads));
    mls.process(smoothed);
    t_algo = seconds_since(t0);
    // Normals come out with an arbitrary sign; orient each like its source point's input
    // normal (what a scan's viewpoint would give), as the other drivers do.
    const auto corr = mls.getCorrespondingIndices();
    result.xyz.resize(smoothed.size() * 3);
    result.nrm.resize(smoothed.size() * 3);
    for (std::size_t i = 0; i < smoothed.size(); ++i) {
      const auto& p = smoothed[i];
      const std::size_t src = corr && i < corr->indices.size() ? std::size_t(corr->indices[i]) : i;
      const float* ref = &input.nrm[3 * src];
      const float dot = p.normal_x * ref[0] + p.normal_y * ref[1] + p.normal_z * ref[2];
      const float sign = dot < 0 ? -1.0f : 1.0f;
      result.xyz[3 * i] = double(p.x) + shift.c[0];
      result.xyz[3 * i + 1] = double(p.y) + shift.c[1];
      result.xyz[3 * i + 2] = double(p.z) + shift.c[2];
      result.nrm[3 * i] = sign * p.normal_x;
      result.nrm[3 * i + 1] = sign * p.normal_y;
      result.nrm[3 * i + 2] = sign * p.normal_z;
    }
    std::printf("spacing %.9g nn_mean %.9g radius %.9g spacing_seconds %.3f\n", spacing, nn,
                radius, t_spacing);
  } else if (algo == "voxel") {
    if (target <= 0) usage();
    const auto pn = to_pn(input, shift);
    double spacing, nn;
    estimate_spacing(to_xyz(input, shift), spacing, nn);
    // Bisection (geometric) on the leaf size for a count within 1% of the target. Only the run
    // at the chosen leaf is timed as "algorithm"; the whole search is reported separately.
    const auto t_search0 = Clock::now();
    pcl::PointCloud<pcl::PointNormal> work, best;
    auto run = [&](double leaf, pcl::PointCloud<pcl::PointNormal>& dst) {
      pcl::VoxelGrid<pcl::PointNormal> vg;
      vg.setInputCloud(pn);
      vg.setLeafSize(float(leaf), float(leaf), float(leaf));
      vg.filter(dst);
      return long(dst.size());
    };
    double lo = 0.2 * spacing, hi = 100 * spacing, chosen = 0, best_err = 1e300;
    int probes;
    for (probes = 0; probes < 40; ++probes) {
      const double mid = std::sqrt(lo * hi);
      const long got = run(mid, work);
      const double err = std::abs(double(got - target)) / double(target);
      if (err < best_err) {
        best_err = err;
        best.swap(work);
        chosen = mid;
      }
      if (err <= 0.01) break;
      if (got > target) lo = mid; else hi = mid;  // larger voxels -> fewer points
    }
    const double t_search = seconds_since(t_search0);
    const auto t0 = Clock::now();
    run(chosen, work);  // the timed run at the chosen leaf size
    t_algo = seconds_since(t0);
    // The voxel grid averages every field, normals included; they come out shorter than unit
    // length, so they are renormalised (outside the timed run).
    result.xyz.resize(best.size() * 3);
    result.nrm.resize(best.size() * 3);
    for (std::size_t i = 0; i < best.size(); ++i) {
      const auto& p = best[i];
      const double len = std::sqrt(double(p.normal_x) * p.normal_x +
                                   double(p.normal_y) * p.normal_y +
                                   double(p.normal_z) * p.normal_z);
      const double inv = len > 0 ? 1.0 / len : 0.0;
      result.xyz[3 * i] = double(p.x) + shift.c[0];
      result.xyz[3 * i + 1] = double(p.y) + shift.c[1];
      result.xyz[3 * i + 2] = double(p.z) + shift.c[2];
      result.nrm[3 * i] = float(p.normal_x * inv);
      result.nrm[3 * i + 1] = float(p.normal_y * inv);
      result.nrm[3 * i + 2] = float(p.normal_z * inv);
    }
    std::printf("param %.9g probes %d search_seconds %.3f leaf_spacings %.3f\n", chosen,
                probes + 1, t_search, chosen / spacing);
  } else {
    usage();
  }

  write_ply(out, result);
  std::printf("algo %s points_in %zu points_out %zu seconds %.3f\n", algo.c_str(), n_in,
              result.size(), t_algo);
  return 0;
} catch (const std::exception& e) {
  std::fprintf(stderr, "pcl_peer: %s\n", e.what());
  return 1;
}
