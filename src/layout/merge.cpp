// Patch merging by the quality metric Phi (see docs/layout.md).
//
// Patches are identified by the smallest leaf id they contain; a merge keeps the smaller id.
// Candidate pairs sit in a lazy-deletion min-heap keyed by (Phi, smaller id, larger id) with
// the version stamps of both patches at evaluation time; an entry whose stamps are outdated is
// skipped when popped. Only pairs whose union satisfies every condition are pushed: the cone
// and the caps are monotone under union, so a pair that fails once can never pass later and
// is dropped for good. The merge loop is serial (its order is the result); the evaluation of
// the pairs around a merged patch runs in parallel and is pushed in neighbour order.
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <queue>

#include "internal.hpp"

namespace specstream::layout::detail {
namespace {

using Support = std::array<Eigen::Vector3d, 4>;
const Support kNoSupport{Eigen::Vector3d::Zero(), Eigen::Vector3d::Zero(),
                         Eigen::Vector3d::Zero(), Eigen::Vector3d::Zero()};

struct PatchState {
  uint32_t count = 0;
  uint32_t version = 0;
  bool alive = true;
  uint32_t boundary = 0;  // B(P): leaves with a neighbour leaf outside P
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  Eigen::Vector3d centre = Eigen::Vector3d::Zero();
  Box3 box;
  double half = 0;  // cone half-angle (support-based, exact)
  Support support = kNoSupport;
  int nsup = 0;
};

struct Entry {
  double phi;
  uint32_t a, b;    // a < b
  uint32_t va, vb;  // version stamps at evaluation
  bool operator>(const Entry& o) const {
    if (phi != o.phi) return phi > o.phi;
    if (a != o.a) return a > o.a;
    return b > o.b;
  }
};

struct Evaluation {
  bool ok = false;
  double phi = 0;
  double half = 0;
  Support support = kNoSupport;
  int nsup = 0;
};

struct Scratch {
  geom::MiniballSolver solver;
  std::vector<Eigen::Vector3d> buf;
  std::vector<uint32_t> first;
};

Scratch& scratch() {
  thread_local Scratch s;
  return s;
}

class Merger {
 public:
  Merger(const MergeInput& in, const LayoutParams& p) : in_(in), p_(p) {}

  std::vector<uint32_t> run(MergeStats& stats) {
    init();
    // Evaluate every leaf pair in parallel; the heap is then built from them in pair order.
    std::vector<std::pair<uint32_t, uint32_t>> pairs;
    for (uint32_t a = 0; a < nleaves(); ++a)
      for (uint32_t k = in_.nb_offsets[a]; k < in_.nb_offsets[a + 1]; ++k)
        if (in_.nb[k] > a) pairs.emplace_back(a, in_.nb[k]);
    std::vector<Evaluation> evals(pairs.size());
    tbb::parallel_for(tbb::blocked_range<size_t>(0, pairs.size(), 32), [&](const auto& r) {
      for (size_t i = r.begin(); i != r.end(); ++i)
        evals[i] = evaluate(pairs[i].first, pairs[i].second);
    });
    std::vector<Entry> heap;
    heap.reserve(pairs.size());
    for (size_t i = 0; i < pairs.size(); ++i) {
      if (evals[i].ok)
        heap.push_back({evals[i].phi, pairs[i].first, pairs[i].second, 0, 0});
      else
        ++stats.rejected;
    }
    std::priority_queue<Entry, std::vector<Entry>, std::greater<Entry>> queue(
        std::greater<Entry>(), std::move(heap));

    std::vector<Evaluation> around;
    while (!queue.empty()) {
      const Entry e = queue.top();
      queue.pop();
      const PatchState& A = st_[e.a];
      const PatchState& B = st_[e.b];
      if (!A.alive || !B.alive || A.version != e.va || B.version != e.vb) continue;
      const Evaluation ev = evaluate(e.a, e.b);  // unchanged patches: same feasibility
      if (!ev.ok) {
        ++stats.rejected;
        continue;
      }
      apply_merge(e.a, e.b, ev);
      ++stats.merges;
      // Re-evaluate every pair touching the merged patch.
      const std::vector<uint32_t>& nbs = nb_[e.a];
      around.assign(nbs.size(), Evaluation{});
      auto eval_range = [&](size_t lo, size_t hi) {
        for (size_t i = lo; i < hi; ++i) around[i] = evaluate(e.a, nbs[i]);
      };
      if (nbs.size() > 2 && st_[e.a].count > 1000) {
        tbb::parallel_for(tbb::blocked_range<size_t>(0, nbs.size(), 1),
                          [&](const auto& r) { eval_range(r.begin(), r.end()); });
      } else {
        eval_range(0, nbs.size());
      }
      for (size_t i = 0; i < nbs.size(); ++i) {
        if (!around[i].ok) {
          ++stats.rejected;
          continue;
        }
        const uint32_t x = std::min(e.a, nbs[i]), y = std::max(e.a, nbs[i]);
        queue.push({around[i].phi, x, y, st_[x].version, st_[y].version});
      }
    }
    std::vector<uint32_t> patch_of(nleaves());
    for (uint32_t l = 0; l < nleaves(); ++l) patch_of[l] = leaf_patch_[l];
    return patch_of;
  }

 private:
  uint32_t nleaves() const { return uint32_t(in_.leaves.size()); }

  void init() {
    const uint32_t n = nleaves();
    st_.assign(n, PatchState{});
    leaves_.assign(n, {});
    nb_.assign(n, {});
    leaf_patch_.resize(n);
    outside_.resize(n);
    tbb::parallel_for(tbb::blocked_range<uint32_t>(0, n, 64), [&](const auto& r) {
      Scratch& s = scratch();
      for (uint32_t l = r.begin(); l != r.end(); ++l) {
        const LeafPatch& lp = in_.leaves[l];
        PatchState& ps = st_[l];
        ps.count = lp.end - lp.begin;
        for (uint32_t k = lp.begin; k < lp.end; ++k) ps.sum += in_.positions_in_order[k];
        ps.centre = ps.sum / double(ps.count);
        ps.box = lp.box;
        const auto normals = in_.normals_in_order.subspan(lp.begin, ps.count);
        const geom::Ball ball = s.solver.solve(normals);
        ps.nsup = ball.support_size;
        for (int q = 0; q < ps.nsup; ++q) ps.support[q] = normals[ball.support[q]];
        ps.half = half_from_support(ball.centre, ps.support, ps.nsup);
        leaf_patch_[l] = l;
        leaves_[l] = {l};
        nb_[l].assign(in_.nb.begin() + in_.nb_offsets[l], in_.nb.begin() + in_.nb_offsets[l + 1]);
        outside_[l] = uint32_t(nb_[l].size());
        ps.boundary = outside_[l] > 0 ? 1 : 0;
      }
    });
  }

  // Every support point lies on the ball's sphere and every other normal inside it; for unit
  // vectors that means the supports have the smallest dot product with the axis, so the cone's
  // half-angle is read off them without another pass over the normals.
  static double half_from_support(const Eigen::Vector3d& centre,
                                  const Support& sup, int nsup) {
    const double len = centre.norm();
    if (len < 1e-9) return M_PI;
    const Eigen::Vector3d axis = centre / len;
    double min_dot = 1.0;
    for (int q = 0; q < nsup; ++q) min_dot = std::min(min_dot, axis.dot(sup[q]));
    return std::acos(std::clamp(min_dot, -1.0, 1.0));
  }

  // Leaves of patch `p` that would become interior when merged with patch `o`.
  uint32_t becoming_interior(uint32_t p, uint32_t o) const {
    uint32_t d = 0;
    for (uint32_t l : leaves_[p]) {
      const uint32_t out = outside_[l];
      if (out == 0) continue;
      uint32_t into_o = 0;
      for (uint32_t k = in_.nb_offsets[l]; k < in_.nb_offsets[l + 1]; ++k)
        if (leaf_patch_[in_.nb[k]] == o) ++into_o;
      if (into_o == out) ++d;
    }
    return d;
  }

  double spring_energy(uint32_t p) const {
    double e = 0;
    for (uint32_t k : nb_[p]) e += (st_[p].centre - st_[k].centre).norm();
    return e;
  }

  Evaluation evaluate(uint32_t i, uint32_t j) const {
    Evaluation ev;
    const PatchState& P = st_[i];
    const PatchState& Q = st_[j];
    const uint64_t n = uint64_t(P.count) + Q.count;
    if (p_.max_patch_points > 0 && n > p_.max_patch_points) return ev;
    Box3 box = P.box;
    box.add(Q.box);
    if (p_.max_patch_extent > 0 && box.diagonal() > p_.max_patch_extent) return ev;

    // Union cone, exactly. Fast path: the ball of the two support sets (<= 8 points) is the
    // union's ball whenever it already holds every normal of both patches, which one in-place
    // pass over their leaf ranges confirms. Otherwise the normals are gathered and solved with
    // the supports and the worst violator tried first.
    Scratch& s = scratch();
    s.buf.clear();
    s.first.clear();
    for (int q = 0; q < P.nsup; ++q) s.buf.push_back(P.support[q]);
    for (int q = 0; q < Q.nsup; ++q) s.buf.push_back(Q.support[q]);
    geom::Ball ball = s.solver.solve(s.buf);
    const double tol = 1e-12 * (1 + ball.squared_radius);
    double worst = tol;
    const Eigen::Vector3d* violator = nullptr;
    for (uint32_t pid : {i, j})
      for (uint32_t l : leaves_[pid]) {
        const LeafPatch& lp = in_.leaves[l];
        for (uint32_t k = lp.begin; k < lp.end; ++k) {
          const double e = (in_.normals_in_order[k] - ball.centre).squaredNorm() -
                           ball.squared_radius;
          if (e > worst) {
            worst = e;
            violator = &in_.normals_in_order[k];
          }
        }
      }
    if (violator) {
      s.buf.push_back(*violator);
      for (uint32_t q = 0; q < s.buf.size(); ++q) s.first.push_back(q);
      for (uint32_t pid : {i, j})
        for (uint32_t l : leaves_[pid]) {
          const LeafPatch& lp = in_.leaves[l];
          s.buf.insert(s.buf.end(), in_.normals_in_order.begin() + lp.begin,
                       in_.normals_in_order.begin() + lp.end);
        }
      ball = s.solver.solve(s.buf, s.first);
    }
    ev.nsup = ball.support_size;
    for (int q = 0; q < ev.nsup; ++q) ev.support[q] = s.buf[ball.support[q]];
    ev.half = half_from_support(ball.centre, ev.support, ev.nsup);
    if (2 * ev.half > p_.max_aperture) return ev;

    const double phi_size = double(P.count) * double(Q.count);
    const double phi_nc = std::max(0.0, 2 * ev.half - 2 * std::max(P.half, Q.half)) + p_.nc_epsilon;
    const double interior = becoming_interior(i, j) + becoming_interior(j, i);
    const double phi_b =
        double(leaves_[i].size() + leaves_[j].size()) / std::max(interior, 0.5);
    const Eigen::Vector3d cu = (P.sum + Q.sum) / double(n);
    double e_union = 0;
    {
      const auto& ni = nb_[i];
      const auto& nj = nb_[j];
      size_t x = 0, y = 0;
      while (x < ni.size() || y < nj.size()) {
        uint32_t k;
        if (y >= nj.size() || (x < ni.size() && ni[x] < nj[y])) {
          k = ni[x++];
        } else if (x >= ni.size() || nj[y] < ni[x]) {
          k = nj[y++];
        } else {
          k = ni[x++];
          ++y;
        }
        if (k == i || k == j) continue;
        e_union += (cu - st_[k].centre).norm();
      }
    }
    const double e_sep = spring_energy(i) + spring_energy(j);
    const double phi_reg = e_union / std::max(e_sep, 1e-300);
    ev.phi = phi_size * phi_nc * phi_b * phi_reg;
    ev.ok = true;
    return ev;
  }

  static void replace_sorted(std::vector<uint32_t>& v, uint32_t from, uint32_t to) {
    auto it = std::lower_bound(v.begin(), v.end(), from);
    if (it != v.end() && *it == from) v.erase(it);
    it = std::lower_bound(v.begin(), v.end(), to);
    if (it == v.end() || *it != to) v.insert(it, to);
  }

  void apply_merge(uint32_t i, uint32_t j, const Evaluation& ev) {
    // Cross edges between the two patches no longer lead outside.
    for (uint32_t l : leaves_[j])
      for (uint32_t k = in_.nb_offsets[l]; k < in_.nb_offsets[l + 1]; ++k) {
        const uint32_t m = in_.nb[k];
        if (leaf_patch_[m] == i) {
          --outside_[l];
          --outside_[m];
        }
      }
    for (uint32_t l : leaves_[j]) leaf_patch_[l] = i;
    std::vector<uint32_t>& li = leaves_[i];
    std::vector<uint32_t>& lj = leaves_[j];
    if (li.size() < lj.size()) li.swap(lj);
    li.insert(li.end(), lj.begin(), lj.end());
    std::vector<uint32_t>().swap(lj);
    std::sort(li.begin(), li.end());
    uint32_t boundary = 0;
    for (uint32_t l : li) boundary += outside_[l] > 0 ? 1 : 0;

    // Neighbour sets: N(i) <- N(i) u N(j) \ {i, j}; j's neighbours now see i.
    std::vector<uint32_t> merged;
    merged.reserve(nb_[i].size() + nb_[j].size());
    std::set_union(nb_[i].begin(), nb_[i].end(), nb_[j].begin(), nb_[j].end(),
                   std::back_inserter(merged));
    merged.erase(std::remove_if(merged.begin(), merged.end(),
                                [&](uint32_t k) { return k == i || k == j; }),
                 merged.end());
    for (uint32_t k : nb_[j])
      if (k != i) replace_sorted(nb_[k], j, i);
    nb_[i].swap(merged);
    std::vector<uint32_t>().swap(nb_[j]);

    PatchState& A = st_[i];
    PatchState& B = st_[j];
    A.count += B.count;
    A.sum += B.sum;
    A.centre = A.sum / double(A.count);
    A.box.add(B.box);
    A.half = ev.half;
    A.support = ev.support;
    A.nsup = ev.nsup;
    A.boundary = boundary;
    ++A.version;
    B.alive = false;
    ++B.version;
  }

  const MergeInput& in_;
  const LayoutParams& p_;
  std::vector<PatchState> st_;
  std::vector<std::vector<uint32_t>> leaves_, nb_;
  std::vector<uint32_t> leaf_patch_, outside_;
};

}  // namespace

std::vector<uint32_t> merge_patches(const MergeInput& in, const LayoutParams& params,
                                    MergeStats& stats) {
  Merger m(in, params);
  return m.run(stats);
}

}  // namespace specstream::layout::detail
