// Patch merging by the quality metric Phi (see docs/layout.md).
//
// Patches are identified by the smallest leaf id they contain; a merge keeps the smaller id.
// Candidate pairs sit in a lazy-deletion min-heap keyed by (Phi, smaller id, larger id) with
// the version stamps of both patches at evaluation time; an entry whose stamps are outdated is
// skipped when popped. Only pairs whose union satisfies every condition are pushed: the cone
// and the caps are monotone under union, so a pair that fails once can never pass later and
// is dropped for good. A pair is pushed with a lower bound of Phi (a lower bound of its union
// cone from the patches' cones and support normals) and gets its exact union cone only when
// that bound comes first.
//
// Merging runs in two phases so that it parallelises without depending on the thread count:
//  1. Inside every merge block (a BSP subtree of a fixed number of points, given by the
//     caller) the greedy loop runs on the block's own leaf graph, blocks in parallel. Blocks
//     share no leaves and see no edge leaving them, so they touch disjoint state.
//  2. The greedy loop runs once more over the whole leaf graph, starting from the phase-1
//     patches: it merges across block borders (where phase 1 left fragments) until no pair
//     is feasible. Most phase-1 patches are already near the caps, so this phase is short.
// Each loop is serial (its order is the result); evaluations of the pairs around a merged
// patch may run in parallel and are pushed in neighbour order.
//
// Per-evaluation cost is kept to O(leaves of the pair + neighbours): the union cone is found
// from the two support sets, growing a subset by its worst outside normal, and leaves whose
// own normal ball lies inside the current ball are not scanned; the number of boundary leaves
// a merge makes interior is read from a per-leaf "only outside patch" id kept up to date by
// the merges.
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

// sole_[l]: no outside neighbour leaf / outside neighbours in more than one patch.
constexpr uint32_t kInterior = UINT32_MAX;
constexpr uint32_t kSeveral = UINT32_MAX - 1;

struct PatchState {
  uint32_t count = 0;
  uint32_t version = 0;
  bool alive = true;
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();  // of its points (centre: Merger::centre_)
  Box3 box;
  double half = 0;  // cone half-angle (support-based, exact)
  Support support = kNoSupport;
  int nsup = 0;
};

// `exact`: phi is the pair's Phi; else a lower bound of it (Merger::evaluate's bound_only).
// phi_b and phi_reg are the pair's boundary and regularity terms as they were when it was
// evaluated (they depend on the neighbours too, which may change meanwhile without a new
// version stamp of a or b): its exact Phi is made from them.
struct Entry {
  double phi;
  uint32_t a, b;    // a < b
  uint32_t va, vb;  // version stamps at evaluation
  bool exact;
  double phi_b, phi_reg;
  bool operator>(const Entry& o) const {
    if (phi != o.phi) return phi > o.phi;
    if (a != o.a) return a > o.a;
    return b > o.b;
  }
};

struct Evaluation {
  bool ok = false;
  double phi = 0;
  double phi_b = 0, phi_reg = 0;  // Phi's terms that depend on the neighbours
  double half = 0;
  Support support = kNoSupport;
  int nsup = 0;
};

struct Scratch {
  geom::MiniballSolver solver;
  std::vector<Eigen::Vector3d> buf;
  std::vector<uint32_t> first;
  std::vector<Evaluation> around;
};

Scratch& scratch() {
  thread_local Scratch s;
  return s;
}

class Merger {
 public:
  Merger(const MergeInput& in, const LayoutParams& p) : in_(in), p_(p) {}

  std::vector<uint32_t> run(MergeStats& stats) {
    const uint32_t n = nleaves();
    init();
    // Blocks: [starts[b], starts[b + 1]) in leaf ids; one block if the caller gave none.
    std::vector<uint32_t> starts(in_.block_starts.begin(), in_.block_starts.end());
    if (starts.empty() || starts.front() != 0) starts.insert(starts.begin(), 0);
    starts.push_back(n);
    const size_t nblocks = starts.size() - 1;
    block_.resize(n);
    for (size_t b = 0; b < nblocks; ++b)
      for (uint32_t l = starts[b]; l < starts[b + 1]; ++l) block_[l] = uint32_t(b);

    if (nblocks > 1) {
      // Phase 1: blocks in parallel, each on its own part of the leaf graph.
      restrict_ = true;
      build_graph(0, n);
      std::vector<MergeStats> block_stats(nblocks);
      tbb::parallel_for(tbb::blocked_range<size_t>(0, nblocks, 1), [&](const auto& r) {
        for (size_t b = r.begin(); b != r.end(); ++b)
          run_queue(starts[b], starts[b + 1], block_stats[b]);
      });
      for (const MergeStats& s : block_stats) {
        stats.merges += s.merges;
        stats.rejected += s.rejected;
      }
    }
    // Phase 2 (the only phase for one block): the whole graph.
    restrict_ = false;
    build_graph(0, n);
    run_queue(0, n, stats);

    std::vector<uint32_t> patch_of(n);
    for (uint32_t l = 0; l < n; ++l) patch_of[l] = leaf_patch_[l];
    return patch_of;
  }

 private:
  uint32_t nleaves() const { return uint32_t(in_.leaves.size()); }
  std::span<const Eigen::Vector3d> group_normals_of(uint32_t l) const {
    const LeafPatch& lp = in_.leaves[l];
    return in_.group_normals.subspan(lp.group_begin, lp.group_end - lp.group_begin);
  }

  // Neighbour leaves of leaf l in the current view of the graph (phase 1: same block only).
  template <class F>
  void for_each_nb(uint32_t l, F&& f) const {
    for (uint32_t k = in_.nb_offsets[l]; k < in_.nb_offsets[l + 1]; ++k) {
      const uint32_t m = in_.nb[k];
      if (restrict_ && block_[m] != block_[l]) continue;
      f(m);
    }
  }

  void init() {
    const uint32_t n = nleaves();
    st_.assign(n, PatchState{});
    leaves_.assign(n, {});
    nb_.assign(n, {});
    dead_.assign(n, {});
    leaf_patch_.resize(n);
    outside_.resize(n);
    sole_.resize(n);
    leaf_centre_.resize(n);
    leaf_radius_.resize(n);
    centre_.resize(n);
    tbb::parallel_for(tbb::blocked_range<uint32_t>(0, n, 64), [&](const auto& r) {
      Scratch& s = scratch();
      for (uint32_t l = r.begin(); l != r.end(); ++l) {
        const LeafPatch& lp = in_.leaves[l];
        PatchState& ps = st_[l];
        ps.count = lp.end - lp.begin;
        for (uint32_t k = lp.begin; k < lp.end; ++k) ps.sum += in_.positions_in_order[k];
        centre_[l] = ps.sum / double(ps.count);
        ps.box = lp.box;
        const auto normals = group_normals_of(l);
        const geom::Ball ball = s.solver.solve(normals);
        ps.nsup = ball.support_size;
        for (int q = 0; q < ps.nsup; ++q) ps.support[q] = normals[ball.support[q]];
        ps.half = half_from_support(ball.centre, ps.support, ps.nsup);
        // The leaf's ball as a bound for the union-cone check: the largest distance from its
        // centre measured over the normals, padded for rounding.
        double r2 = 0;
        for (const auto& v : normals) r2 = std::max(r2, (v - ball.centre).squaredNorm());
        leaf_centre_[l] = ball.centre;
        leaf_radius_[l] = std::sqrt(r2) * (1 + 1e-12) + 1e-15;
        leaf_patch_[l] = l;
        leaves_[l] = {l};
      }
    });
  }

  // Patch neighbour lists, outside counts and sole ids of leaves [lo, hi) from the leaf graph
  // in the current view and the current patches.
  void build_graph(uint32_t lo, uint32_t hi) {
    tbb::parallel_for(tbb::blocked_range<uint32_t>(lo, hi, 256), [&](const auto& r) {
      for (uint32_t l = r.begin(); l != r.end(); ++l) {
        uint32_t out = 0;
        const uint32_t own = leaf_patch_[l];
        for_each_nb(l, [&](uint32_t m) { out += leaf_patch_[m] != own; });
        outside_[l] = out;
        update_sole(l);
      }
    });
    tbb::parallel_for(tbb::blocked_range<uint32_t>(lo, hi, 64), [&](const auto& r) {
      for (uint32_t p = r.begin(); p != r.end(); ++p) {
        std::vector<uint32_t>& v = nb_[p];
        v.clear();
        if (!st_[p].alive) continue;
        for (uint32_t l : leaves_[p])
          for_each_nb(l, [&](uint32_t m) {
            if (leaf_patch_[m] != p) v.push_back(leaf_patch_[m]);
          });
        std::sort(v.begin(), v.end());
        v.erase(std::unique(v.begin(), v.end()), v.end());
      }
    });
  }

  void update_sole(uint32_t l) {
    if (outside_[l] == 0) {
      sole_[l] = kInterior;
      return;
    }
    const uint32_t own = leaf_patch_[l];
    uint32_t sole = kInterior;
    for_each_nb(l, [&](uint32_t m) {
      const uint32_t q = leaf_patch_[m];
      if (q == own || sole == kSeveral) return;
      sole = (sole == kInterior || sole == q) ? q : kSeveral;
    });
    sole_[l] = sole;
  }

  // The greedy loop over the patches of leaves [lo, hi): all current neighbouring pairs are
  // evaluated, then merged lowest Phi first until no feasible pair is left.
  void run_queue(uint32_t lo, uint32_t hi, MergeStats& stats) {
    std::vector<std::pair<uint32_t, uint32_t>> pairs;
    for (uint32_t a = lo; a < hi; ++a)
      if (st_[a].alive)
        for (uint32_t b : nb_[a])
          if (b > a) pairs.emplace_back(a, b);
    // Pairs known infeasible (from phase 1) are not evaluated again.
    pairs.erase(std::remove_if(pairs.begin(), pairs.end(),
                               [&](const auto& pr) { return is_dead(pr.first, pr.second); }),
                pairs.end());
    // Only Phi's bound, its two neighbour terms and feasibility are kept here (a full
    // Evaluation with its supports is several times the size, which for millions of initial
    // pairs is gigabytes).
    std::vector<double> phis(pairs.size()), phi_bs(pairs.size()), phi_regs(pairs.size());
    std::vector<uint8_t> feasible(pairs.size());
    tbb::parallel_for(tbb::blocked_range<size_t>(0, pairs.size(), 32), [&](const auto& r) {
      for (size_t i = r.begin(); i != r.end(); ++i) {
        const Evaluation ev = evaluate(pairs[i].first, pairs[i].second, nullptr, true);
        phis[i] = ev.phi;
        phi_bs[i] = ev.phi_b;
        phi_regs[i] = ev.phi_reg;
        feasible[i] = ev.ok;
      }
    });
    std::vector<Entry> heap;
    heap.reserve(pairs.size());
    for (size_t i = 0; i < pairs.size(); ++i) {
      if (feasible[i]) {
        heap.push_back({phis[i], pairs[i].first, pairs[i].second, st_[pairs[i].first].version,
                        st_[pairs[i].second].version, false, phi_bs[i], phi_regs[i]});
      } else {
        ++stats.rejected;
        mark_dead(pairs[i].first, pairs[i].second);
      }
    }
    std::vector<double>().swap(phis);
    std::vector<double>().swap(phi_bs);
    std::vector<double>().swap(phi_regs);
    std::vector<uint8_t>().swap(feasible);
    std::vector<std::pair<uint32_t, uint32_t>>().swap(pairs);
    std::priority_queue<Entry, std::vector<Entry>, std::greater<Entry>> queue(
        std::greater<Entry>(), std::move(heap));

    // Local, not thread-local: the evaluations below may run nested parallel work, during
    // which this thread can pick up another block's loop.
    std::vector<Evaluation> around;
    std::vector<uint32_t> live;
    while (!queue.empty()) {
      const Entry e = queue.top();
      queue.pop();
      const PatchState& A = st_[e.a];
      const PatchState& B = st_[e.b];
      if (!A.alive || !B.alive || A.version != e.va || B.version != e.vb) continue;
      // Pairs enter the queue with a lower bound of Phi and are evaluated exactly only when
      // the bound comes first: most pairs around a merged patch go stale (a later merge takes
      // one of them) before their turn, and they are never evaluated exactly. An exact Phi
      // that still comes first is the lowest of every pair's (each entry is at most its pair's
      // Phi), so the merges are those of evaluating every pair exactly, in the same order.
      const Evaluation ev = union_cone(e.a, e.b, false);  // unchanged patches: same cone
      if (!ev.ok) {
        ++stats.rejected;
        mark_dead(e.a, e.b);
        continue;
      }
      if (!e.exact) {
        const Entry x{phi_of(A, B, ev.half, e.phi_b, e.phi_reg),
                      e.a,
                      e.b,
                      e.va,
                      e.vb,
                      true,
                      e.phi_b,
                      e.phi_reg};
        if (!queue.empty() && x > queue.top()) {
          queue.push(x);
          continue;
        }
      }
      apply_merge(e.a, e.b, ev);
      ++stats.merges;
      // Re-evaluate every pair touching the merged patch, except those known infeasible: a
      // neighbour infeasible with either part is infeasible with the union (every condition
      // is monotone under union), and apply_merge carried those over.
      const std::vector<uint32_t>& dead = dead_[e.a];
      live.clear();
      {
        size_t d = 0;
        for (uint32_t k : nb_[e.a]) {
          while (d < dead.size() && dead[d] < k) ++d;
          if (d == dead.size() || dead[d] != k) live.push_back(k);
        }
      }
      const std::vector<uint32_t>& nbs = live;
      around.assign(nbs.size(), Evaluation{});
      const double spring_a = spring_energy(e.a);
      auto eval_range = [&](size_t lo2, size_t hi2) {
        for (size_t i = lo2; i < hi2; ++i) around[i] = evaluate(e.a, nbs[i], &spring_a, true);
      };
      if (nbs.size() > 4 && st_[e.a].count > 1000) {
        tbb::parallel_for(tbb::blocked_range<size_t>(0, nbs.size(), 2),
                          [&](const auto& r) { eval_range(r.begin(), r.end()); });
      } else {
        eval_range(0, nbs.size());
      }
      for (size_t i = 0; i < nbs.size(); ++i) {
        if (!around[i].ok) {
          ++stats.rejected;
          mark_dead(e.a, nbs[i]);
          continue;
        }
        const uint32_t x = std::min(e.a, nbs[i]), y = std::max(e.a, nbs[i]);
        queue.push({around[i].phi, x, y, st_[x].version, st_[y].version, false, around[i].phi_b,
                    around[i].phi_reg});
      }
    }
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

  // Leaves of patch `p` that would become interior when merged with patch `o`: those whose
  // outside neighbours all lie in `o`.
  uint32_t becoming_interior(uint32_t p, uint32_t o) const {
    uint32_t d = 0;
    for (uint32_t l : leaves_[p]) d += sole_[l] == o;
    return d;
  }

  double spring_energy(uint32_t p) const {
    double e = 0;
    const Eigen::Vector3d c = centre_[p];
    for (uint32_t k : nb_[p]) e += (c - centre_[k]).norm();
    return e;
  }

  static constexpr size_t kMaxSubset = 64;

  // The normal of patches i and j farthest outside `ball` (by more than a relative 1e-12), or
  // null. A leaf whose own ball lies inside `ball` holds no such normal and is skipped, which
  // leaves the answer unchanged.
  const Eigen::Vector3d* worst_outside(uint32_t i, uint32_t j, const geom::Ball& ball) const {
    const double tol = 1e-12 * (1 + ball.squared_radius);
    const double r_ball = std::sqrt(ball.squared_radius);
    double worst = tol;
    const Eigen::Vector3d* violator = nullptr;
    for (uint32_t pid : {i, j})
      for (uint32_t l : leaves_[pid]) {
        const double reach = (leaf_centre_[l] - ball.centre).norm() + leaf_radius_[l];
        if (reach <= r_ball || reach * reach <= ball.squared_radius + 0.5 * tol) continue;
        for (const Eigen::Vector3d& v : group_normals_of(l)) {
          const double e = (v - ball.centre).squaredNorm() - ball.squared_radius;
          if (e > worst) {
            worst = e;
            violator = &v;
          }
        }
      }
    return violator;
  }

  // Phi from its terms (always multiplied in this order, so an exact Phi made later from the
  // stored terms is the same double).
  double phi_of(const PatchState& P, const PatchState& Q, double half, double phi_b,
                double phi_reg) const {
    const double phi_size = double(P.count) * double(Q.count);
    const double phi_nc = std::max(0.0, 2 * half - 2 * std::max(P.half, Q.half)) + p_.nc_epsilon;
    return phi_size * phi_nc * phi_b * phi_reg;
  }

  // The pair's size and extent conditions and its union cone; ok when they all hold. With
  // `bound_only` half is a lower bound of the union cone's, and ok means "not known
  // infeasible".
  Evaluation union_cone(uint32_t i, uint32_t j, bool bound_only) const {
    Evaluation ev;
    const PatchState& P = st_[i];
    const PatchState& Q = st_[j];
    const uint64_t n = uint64_t(P.count) + Q.count;
    if (p_.max_patch_points > 0 && n > p_.max_patch_points) return ev;
    Box3 box = P.box;
    box.add(Q.box);
    if (p_.max_patch_extent > 0 && box.diagonal() > p_.max_patch_extent) return ev;
    if (bound_only) {
      // The union's cone holds both patches' cones and every pair of their normals, so its
      // half-angle is at least each patch's and half the widest angle between a support
      // normal of one and one of the other (a few dot products instead of a ball).
      double min_dot = 1.0;
      for (int a = 0; a < P.nsup; ++a)
        for (int b = 0; b < Q.nsup; ++b)
          min_dot = std::min(min_dot, P.support[a].dot(Q.support[b]));
      const double half =
          std::max({P.half, Q.half, 0.5 * std::acos(std::clamp(min_dot, -1.0, 1.0))});
      // A margin far above the rounding of the halves keeps the bound below the exact cone's.
      ev.half = std::max(0.0, half - 1e-9);
      if (2 * ev.half > p_.max_aperture) return ev;
      ev.ok = true;
      return ev;
    }
    // Union cone, exactly: the smallest ball of the normals of both patches. Start from the
    // ball of the two support sets (<= 8 points) and add the worst outside normal until the
    // ball of the growing subset holds every normal; that ball is then the union's (a subset's
    // ball holding the whole set is the set's ball). Past kMaxSubset points (never seen in
    // practice) the normals are gathered and solved directly, with the subset in front.
    Scratch& s = scratch();
    s.buf.clear();
    for (int q = 0; q < P.nsup; ++q) s.buf.push_back(P.support[q]);
    for (int q = 0; q < Q.nsup; ++q) s.buf.push_back(Q.support[q]);
    geom::Ball ball;
    for (;;) {
      ball = s.solver.solve(s.buf);
      // The subset's cone is the narrowest holding the subset, so it is never wider than the
      // union's: once it breaks the bound the pair is infeasible, without scanning the rest.
      // (Opposed normals, e.g. wrongly signed ones, end most infeasible pairs right here.)
      {
        Support sub;
        for (int q = 0; q < ball.support_size; ++q) sub[q] = s.buf[ball.support[q]];
        if (2 * half_from_support(ball.centre, sub, ball.support_size) > p_.max_aperture)
          return ev;
      }
      const Eigen::Vector3d* violator = worst_outside(i, j, ball);
      if (!violator) break;
      s.buf.push_back(*violator);
      if (s.buf.size() > kMaxSubset) {
        s.first.clear();
        for (uint32_t q = 0; q < s.buf.size(); ++q) s.first.push_back(q);
        for (uint32_t pid : {i, j})
          for (uint32_t l : leaves_[pid]) {
            const auto g = group_normals_of(l);
            s.buf.insert(s.buf.end(), g.begin(), g.end());
          }
        ball = s.solver.solve(s.buf, s.first);
        break;
      }
    }
    ev.nsup = ball.support_size;
    for (int q = 0; q < ev.nsup; ++q) ev.support[q] = s.buf[ball.support[q]];
    ev.half = half_from_support(ball.centre, ev.support, ev.nsup);
    if (2 * ev.half > p_.max_aperture) return ev;
    ev.ok = true;
    return ev;
  }

  // The pair's Evaluation: its union cone (a lower bound with `bound_only`) and Phi (a lower
  // bound then). `spring_i`, when given, is spring_energy(i) (the same for every pair of i's).
  Evaluation evaluate(uint32_t i, uint32_t j, const double* spring_i, bool bound_only) const {
    Evaluation ev = union_cone(i, j, bound_only);
    if (!ev.ok) return ev;
    const PatchState& P = st_[i];
    const PatchState& Q = st_[j];
    const uint64_t n = uint64_t(P.count) + Q.count;
    const double interior = becoming_interior(i, j) + becoming_interior(j, i);
    ev.phi_b = double(leaves_[i].size() + leaves_[j].size()) / std::max(interior, 0.5);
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
        e_union += (cu - centre_[k]).norm();
      }
    }
    const double e_sep = (spring_i ? *spring_i : spring_energy(i)) + spring_energy(j);
    ev.phi_reg = e_union / std::max(e_sep, 1e-300);
    ev.phi = phi_of(P, Q, ev.half, ev.phi_b, ev.phi_reg);
    return ev;
  }

  static void insert_sorted(std::vector<uint32_t>& v, uint32_t x) {
    const auto it = std::lower_bound(v.begin(), v.end(), x);
    if (it == v.end() || *it != x) v.insert(it, x);
  }
  bool is_dead(uint32_t a, uint32_t b) const {
    return std::binary_search(dead_[a].begin(), dead_[a].end(), b);
  }
  // Both directions: dead_[p] holds the patches known infeasible with p (always neighbours of
  // p, as neighbour sets only grow by merges), sorted.
  void mark_dead(uint32_t a, uint32_t b) {
    insert_sorted(dead_[a], b);
    insert_sorted(dead_[b], a);
  }

  static void replace_sorted(std::vector<uint32_t>& v, uint32_t from, uint32_t to) {
    auto it = std::lower_bound(v.begin(), v.end(), from);
    if (it != v.end() && *it == from) v.erase(it);
    it = std::lower_bound(v.begin(), v.end(), to);
    if (it == v.end() || *it != to) v.insert(it, to);
  }

  void apply_merge(uint32_t i, uint32_t j, const Evaluation& ev) {
    // Cross edges between the two patches no longer lead outside. The leaves whose set of
    // outside patches changes are those of i and j next to the other patch, and the leaves of
    // third patches next to j (they now see i instead); their sole ids are refreshed below.
    std::vector<uint32_t>& touched = touched_;
    touched.clear();
    for (uint32_t l : leaves_[j])
      for_each_nb(l, [&](uint32_t m) {
        const uint32_t q = leaf_patch_[m];
        if (q == i) {
          --outside_[l];
          --outside_[m];
          touched.push_back(l);
          touched.push_back(m);
        } else if (q != j) {
          touched.push_back(m);
        }
      });
    for (uint32_t l : leaves_[j]) leaf_patch_[l] = i;
    for (uint32_t l : touched) update_sole(l);

    std::vector<uint32_t>& li = leaves_[i];
    std::vector<uint32_t>& lj = leaves_[j];
    if (li.size() < lj.size()) li.swap(lj);
    li.insert(li.end(), lj.begin(), lj.end());
    std::vector<uint32_t>().swap(lj);
    std::sort(li.begin(), li.end());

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

    // Known-infeasible sets: D(i) <- D(i) u D(j) \ {i, j}; patches infeasible with j are
    // infeasible with i u j.
    merged.clear();
    std::set_union(dead_[i].begin(), dead_[i].end(), dead_[j].begin(), dead_[j].end(),
                   std::back_inserter(merged));
    merged.erase(std::remove_if(merged.begin(), merged.end(),
                                [&](uint32_t k) { return k == i || k == j; }),
                 merged.end());
    for (uint32_t k : dead_[j])
      if (k != i) replace_sorted(dead_[k], j, i);
    dead_[i].swap(merged);
    std::vector<uint32_t>().swap(dead_[j]);

    PatchState& A = st_[i];
    PatchState& B = st_[j];
    A.count += B.count;
    A.sum += B.sum;
    centre_[i] = A.sum / double(A.count);
    A.box.add(B.box);
    A.half = ev.half;
    A.support = ev.support;
    A.nsup = ev.nsup;
    ++A.version;
    B.alive = false;
    ++B.version;
  }

  const MergeInput& in_;
  const LayoutParams& p_;
  bool restrict_ = false;  // phase 1: edges between blocks are invisible
  std::vector<PatchState> st_;
  std::vector<std::vector<uint32_t>> leaves_, nb_;
  std::vector<std::vector<uint32_t>> dead_;  // per patch: patches known infeasible with it
  std::vector<uint32_t> leaf_patch_, outside_, sole_, block_;
  // Per patch: the mean of its points, packed apart from PatchState (the Phi terms read the
  // centres of every neighbour of a pair: one cache line of PatchState each when it was there).
  std::vector<Eigen::Vector3d> centre_;
  std::vector<Eigen::Vector3d> leaf_centre_;  // per leaf: ball of its normals (centre,
  std::vector<double> leaf_radius_;           // radius bound)
  // Scratch of apply_merge. Each phase-1 block runs serially in one task, but blocks run
  // concurrently, so this must be per thread.
  static thread_local std::vector<uint32_t> touched_;
};

thread_local std::vector<uint32_t> Merger::touched_;

}  // namespace

std::vector<uint32_t> merge_patches(const MergeInput& in, const LayoutParams& params,
                                    MergeStats& stats) {
  Merger m(in, params);
  return m.run(stats);
}

}  // namespace specstream::layout::detail
