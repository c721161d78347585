// View parsing and camera fitting.
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <sstream>

#include "specstream/core/error.hpp"
#include "specstream/render/render.hpp"

namespace specstream::render {

ViewSpec parse_view(const std::string& text, bool perspective) {
  ViewSpec v;
  v.perspective = perspective;
  if (text == "auto") {
    v.kind = ViewKind::kAuto;
  } else if (text == "front") {
    v.kind = ViewKind::kFront;
  } else if (text == "top") {
    v.kind = ViewKind::kTop;
  } else if (text == "side") {
    v.kind = ViewKind::kSide;
  } else {
    double d[3];
    char c1 = 0, c2 = 0;
    std::istringstream in(text);
    if (!(in >> d[0] >> c1 >> d[1] >> c2 >> d[2]) || c1 != ',' || c2 != ',' || !in.eof() ||
        !std::isfinite(d[0]) || !std::isfinite(d[1]) || !std::isfinite(d[2]))
      throw UsageError("--view: expected auto, front, top, side or a direction x,y,z, got '" +
                       text + "'");
    v.kind = ViewKind::kDirection;
    v.direction = Eigen::Vector3d(d[0], d[1], d[2]);
    if (v.direction.norm() < 1e-12) throw UsageError("--view: the direction must not be zero");
    v.direction.normalize();
  }
  return v;
}

namespace {

// Flips v so that its largest-magnitude component is positive (eigenvector signs are arbitrary).
Eigen::Vector3d canonical_sign(Eigen::Vector3d v) {
  int k = 0;
  for (int i = 1; i < 3; ++i)
    if (std::abs(v[i]) > std::abs(v[k]) + 1e-12) k = i;
  return v[k] < 0 ? Eigen::Vector3d(-v) : v;
}

}  // namespace

Camera fit_camera(std::span<const std::span<const Point>> clouds, const ViewSpec& view, int w,
                  int h, double margin) {
  if (w <= 0 || h <= 0) throw UsageError("image size must be positive");
  // Centroid and covariance, serially so the camera never depends on the thread count.
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  uint64_t count = 0;
  for (const auto& cloud : clouds)
    for (const Point& q : cloud)
      if (finite_position(q)) {
        sum += Eigen::Vector3d(q.p[0], q.p[1], q.p[2]);
        ++count;
      }
  if (count == 0) throw Error("nothing to render: no points with finite coordinates");
  const Eigen::Vector3d centre = sum / double(count);
  Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
  double radius = 0;
  for (const auto& cloud : clouds)
    for (const Point& q : cloud)
      if (finite_position(q)) {
        const Eigen::Vector3d d = Eigen::Vector3d(q.p[0], q.p[1], q.p[2]) - centre;
        cov += d * d.transpose();
        radius = std::max(radius, d.norm());
      }
  if (radius <= 0) radius = 1;

  Camera cam;
  cam.width = w;
  cam.height = h;
  cam.perspective = view.perspective;
  Eigen::Vector3d forward(0, 0, -1), up_hint(0, 1, 0);
  switch (view.kind) {
    case ViewKind::kFront: forward = {0, 0, -1}, up_hint = {0, 1, 0}; break;
    case ViewKind::kTop: forward = {0, -1, 0}, up_hint = {0, 0, -1}; break;
    case ViewKind::kSide: forward = {-1, 0, 0}, up_hint = {0, 1, 0}; break;
    case ViewKind::kDirection:
      forward = view.direction.normalized();
      up_hint = std::abs(forward.y()) < 0.99 ? Eigen::Vector3d(0, 1, 0)
                                             : Eigen::Vector3d(0, 0, forward.y() > 0 ? 1 : -1);
      break;
    case ViewKind::kAuto: {
      // A three-quarter view: the smallest principal axis plays "up" (the normal of a flat
      // scan, the axis of a torus), the camera is raised 50 degrees above the plane of the other
      // two and turned 25 degrees off the middle axis, so the largest axis runs across.
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(cov);
      const Eigen::Vector3d e0 = canonical_sign(eig.eigenvectors().col(0));
      const Eigen::Vector3d e1 = canonical_sign(eig.eigenvectors().col(1));
      const Eigen::Vector3d e2 = e0.cross(e1);  // right-handed frame
      const double el = 50 * M_PI / 180, az = 25 * M_PI / 180;
      const Eigen::Vector3d offset =
          std::cos(el) * (-std::cos(az) * e1 + std::sin(az) * e2) + std::sin(el) * e0;
      forward = -offset.normalized();
      up_hint = e0;
      break;
    }
  }
  cam.forward = forward.normalized();
  cam.up = (up_hint - up_hint.dot(cam.forward) * cam.forward).normalized();
  cam.right = cam.forward.cross(cam.up);

  const double fov = std::clamp(view.fov_degrees, 5.0, 120.0) * M_PI / 180;
  const double distance = view.perspective ? radius / std::sin(fov / 2) : 3 * radius;
  cam.eye = centre - distance * cam.forward;
  cam.near_depth = view.perspective ? 1e-6 * distance : -1e300;

  // Fit the projected extent of every point into the image (minus margins).
  double amin = 1e300, amax = -1e300, bmin = 1e300, bmax = -1e300;
  for (const auto& cloud : clouds)
    for (const Point& q : cloud) {
      if (!finite_position(q)) continue;
      const Eigen::Vector3d d = Eigen::Vector3d(q.p[0], q.p[1], q.p[2]) - cam.eye;
      const double depth = d.dot(cam.forward);
      double a = d.dot(cam.right), b = d.dot(cam.up);
      if (view.perspective) {
        if (depth <= cam.near_depth) continue;
        a /= depth, b /= depth;
      }
      amin = std::min(amin, a), amax = std::max(amax, a);
      bmin = std::min(bmin, b), bmax = std::max(bmax, b);
    }
  const double usable_w = w * (1 - 2 * margin), usable_h = h * (1 - 2 * margin);
  const double span_a = std::max(amax - amin, 1e-12), span_b = std::max(bmax - bmin, 1e-12);
  cam.focal = std::min(usable_w / span_a, usable_h / span_b);
  cam.cx = 0.5 * w - cam.focal * 0.5 * (amin + amax);
  cam.cy = 0.5 * h + cam.focal * 0.5 * (bmin + bmax);
  return cam;
}

}  // namespace specstream::render
