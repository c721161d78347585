// Smallest enclosing ball in 3D by move-to-front with pivoting.
//
// The boundary basis keeps, for the current support set (<= 4 points), the centre and squared
// radius of the smallest ball with those points on its boundary, updated incrementally by an
// orthogonalisation of the support vectors. The move-to-front list is a doubly linked list in
// index arrays so that moves are O(1) and nothing is allocated per point.
#include "specstream/geom/miniball.hpp"

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>

namespace specstream::geom {
namespace {

constexpr int kDim = 3;

class Basis {
 public:
  void reset() {
    m_ = 0;
    c_[0].setZero();
    cur_c_ = c_[0];
    cur_r2_ = -1;
  }
  int size() const { return m_; }
  const Eigen::Vector3d& centre() const { return cur_c_; }
  double squared_radius() const { return cur_r2_; }
  double excess(const Eigen::Vector3d& p) const { return (p - cur_c_).squaredNorm() - cur_r2_; }
  void pop() { --m_; }

  bool push(const Eigen::Vector3d& p) {
    if (m_ == 0) {
      q0_ = p;
      c_[0] = p;
      r2_[0] = 0;
    } else {
      Eigen::Vector3d v = p - q0_;
      double a[kDim + 1];
      for (int i = 1; i < m_; ++i) a[i] = 2.0 / z_[i] * v_[i].dot(v);
      for (int i = 1; i < m_; ++i) v -= a[i] * v_[i];
      v_[m_] = v;
      z_[m_] = 2.0 * v.squaredNorm();
      // A new support point (nearly) affinely dependent on the others adds no constraint.
      if (z_[m_] < kEps * cur_r2_) return false;
      const double e = (p - c_[m_ - 1]).squaredNorm() - r2_[m_ - 1];
      const double f = e / z_[m_];
      c_[m_] = c_[m_ - 1] + f * v;
      r2_[m_] = r2_[m_ - 1] + e * f / 2;
    }
    cur_c_ = c_[m_];
    cur_r2_ = r2_[m_];
    ++m_;
    return true;
  }

 private:
  static constexpr double kEps = 1e-28;
  int m_ = 0;
  Eigen::Vector3d q0_, v_[kDim + 1], c_[kDim + 1], cur_c_;
  double z_[kDim + 1] = {}, r2_[kDim + 1] = {}, cur_r2_ = -1;
};

// Move-to-front list over point indices with a sentinel node `head` (= n).
struct MtfList {
  int32_t* next;
  int32_t* prev;
  int32_t head;
  int32_t begin() const { return next[head]; }
  void unlink(int32_t j) {
    next[prev[j]] = next[j];
    prev[next[j]] = prev[j];
  }
  void push_front(int32_t j) {
    next[j] = next[head];
    prev[j] = head;
    prev[next[head]] = j;
    next[head] = j;
  }
};

class Solver {
 public:
  Solver(const Eigen::Vector3d* pts, MtfList list) : p_(pts), l_(list) {}

  void run() {
    b_.reset();
    support_end_ = l_.begin();
    pivot();
  }
  const Basis& basis() const { return b_; }
  int32_t support_end() const { return support_end_; }

 private:
  void move_to_front(int32_t j) {
    if (support_end_ == j) support_end_ = l_.next[j];
    if (l_.begin() == j) return;
    l_.unlink(j);
    l_.push_front(j);
  }

  // Smallest ball of the list prefix before `stop` with the basis points on the boundary.
  void mtf(int32_t stop) {
    support_end_ = l_.begin();
    if (b_.size() == kDim + 1) return;
    for (int32_t k = l_.begin(); k != stop;) {
      const int32_t j = k;
      k = l_.next[k];
      if (b_.excess(p_[j]) > 0 && b_.push(p_[j])) {
        mtf(j);
        b_.pop();
        move_to_front(j);
      }
    }
  }

  void pivot() {
    const int32_t end = l_.head;
    int32_t t = l_.next[l_.begin()];
    mtf(t);
    double max_e = 0, old_r2 = 0;
    do {
      int32_t piv = -1;
      max_e = 0;
      for (int32_t k = t; k != end; k = l_.next[k]) {
        const double e = b_.excess(p_[k]);
        if (e > max_e) {
          max_e = e;
          piv = k;
        }
      }
      if (max_e > 0) {
        t = support_end_;
        if (t == piv) t = l_.next[t];
        old_r2 = b_.squared_radius();
        b_.push(p_[piv]);
        mtf(support_end_);
        b_.pop();
        move_to_front(piv);
      }
    } while (max_e > 0 && b_.squared_radius() > old_r2);
  }

  const Eigen::Vector3d* p_;
  MtfList l_;
  Basis b_;
  int32_t support_end_ = 0;
};

}  // namespace

Ball MiniballSolver::solve(std::span<const Eigen::Vector3d> points) { return solve(points, {}); }

Ball MiniballSolver::solve(std::span<const Eigen::Vector3d> points,
                           std::span<const uint32_t> first) {
  Ball ball;
  const auto n = static_cast<int32_t>(points.size());
  if (n == 0) return ball;
  next_.resize(n + 1);
  prev_.resize(n + 1);
  // Build the list: `first` entries (deduplicated, in range) in front, then the rest in order.
  MtfList l{next_.data(), prev_.data(), n};
  l.next[n] = n;
  l.prev[n] = n;
  // Mark via prev_ = -2 for "already placed".
  for (int32_t i = 0; i < n; ++i) prev_[i] = -1;
  int32_t tail = n;
  auto append = [&](int32_t j) {
    l.next[tail] = j;
    l.prev[j] = tail;
    l.next[j] = n;
    l.prev[n] = j;
    tail = j;
  };
  for (uint32_t f : first)
    if (f < uint32_t(n) && prev_[f] == -1) append(int32_t(f));
  for (int32_t i = 0; i < n; ++i)
    if (prev_[i] == -1) append(i);

  Solver s(points.data(), l);
  s.run();
  ball.centre = s.basis().centre();
  ball.squared_radius = std::max(0.0, s.basis().squared_radius());
  int k = 0;
  for (int32_t j = l.begin(); j != s.support_end() && j != n && k < 4; j = l.next[j])
    ball.support[k++] = uint32_t(j);
  ball.support_size = k;
  return ball;
}

double cone_half_angle(const Eigen::Vector3d& axis, std::span<const Eigen::Vector3d> normals) {
  double min_dot = 1.0;
  for (const auto& n : normals) min_dot = std::min(min_dot, axis.dot(n));
  return std::acos(std::clamp(min_dot, -1.0, 1.0));
}

NormalCone MiniballSolver::cone(std::span<const Eigen::Vector3d> unit_normals) {
  return cone(unit_normals, {}, nullptr);
}

NormalCone MiniballSolver::cone(std::span<const Eigen::Vector3d> unit_normals,
                                std::span<const uint32_t> first, Ball* ball_out) {
  NormalCone c;
  if (unit_normals.empty()) {
    if (ball_out) *ball_out = Ball{};
    return c;
  }
  const Ball b = solve(unit_normals, first);
  if (ball_out) *ball_out = b;
  const double len = b.centre.norm();
  if (len < 1e-9) {
    c.half_angle = M_PI;
    return c;
  }
  c.axis = b.centre / len;
  c.half_angle = cone_half_angle(c.axis, unit_normals);
  return c;
}

namespace {
MiniballSolver& local_solver() {
  thread_local MiniballSolver solver;
  return solver;
}
}  // namespace

Ball miniball(std::span<const Eigen::Vector3d> points) { return local_solver().solve(points); }

NormalCone normal_cone(std::span<const Eigen::Vector3d> unit_normals) {
  return local_solver().cone(unit_normals);
}

NormalCone normal_cone(std::span<const Eigen::Vector3f> unit_normals) {
  thread_local std::vector<Eigen::Vector3d> tmp;
  tmp.resize(unit_normals.size());
  for (size_t i = 0; i < unit_normals.size(); ++i) tmp[i] = unit_normals[i].cast<double>();
  return local_solver().cone(tmp);
}

NormalCone enclosing_cone(const NormalCone& a, const NormalCone& b) {
  const double d = std::acos(std::clamp(a.axis.dot(b.axis), -1.0, 1.0));
  if (d + b.half_angle <= a.half_angle) return a;
  if (d + a.half_angle <= b.half_angle) return b;
  NormalCone c;
  c.half_angle = 0.5 * (a.half_angle + b.half_angle + d);
  if (c.half_angle >= M_PI) {
    c.half_angle = M_PI;
    c.axis = a.axis;
    return c;
  }
  // Rotate a.axis towards b.axis by (half - a.half) within their common plane.
  const double t = c.half_angle - a.half_angle;
  Eigen::Vector3d perp = b.axis - a.axis.dot(b.axis) * a.axis;
  const double pl = perp.norm();
  if (pl < 1e-15) {
    // Antipodal axes: any great circle through a.axis works; pick a fixed perpendicular.
    perp = a.axis.unitOrthogonal();
  } else {
    perp /= pl;
  }
  c.axis = (std::cos(t) * a.axis + std::sin(t) * perp).normalized();
  return c;
}

}  // namespace specstream::geom
