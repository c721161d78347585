// The persisted top tree (docs/bsp-format.md): serialisation, validation, adjacency.
#include "specstream/core/bytes.hpp"
#include "specstream/bsp/block_tree.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <functional>

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"

namespace specstream::bsp {
namespace {

constexpr uint8_t kMagic[8] = {0x89, 'S', 'S', 'B', '\r', '\n', 0x1A, '\n'};
constexpr uint32_t kHeaderBytes = 72;
constexpr uint32_t kNodeBytes = 96;
constexpr uint32_t kTrailerBytes = 8;
constexpr uint32_t kMaxChunkPoints = 1u << 24;
// A file larger than this is refused before it is read (2^26 nodes ~ 6 GiB is far beyond
// any tree of blocks; a damaged count must not make us allocate it).
constexpr uint64_t kMaxNodes = 1ull << 26;

static_assert(sizeof(double) == 8 && sizeof(float) == 4, "IEEE-754 sizes expected");

using bytes::get;
using bytes::hex;
using bytes::put;

uint64_t node_offset(size_t i) {
  return kHeaderBytes + uint64_t(kNodeBytes) * i;
}

// Offsets of node fields inside a node record (docs/bsp-format.md §2.2).
enum NodeField : uint32_t {
  kLo = 0,
  kHi = 24,
  kSplit = 48,
  kBegin = 56,
  kEnd = 64,
  kAxis = 72,
  kLeft = 76,
  kRight = 80,
  kParent = 84,
  kBlock = 88,
  kNodeReserved = 92
};

// Reports a violation at (node, field) or, with node < 0, at a header/block-table offset.
using Fail = std::function<void(int64_t node, uint64_t field_or_offset, const std::string&)>;

void check_tree(const BlockTree& t, const Fail& fail) {
  const size_t nn = t.nodes.size(), nb = t.blocks.size();
  if ((t.points == 0) != (nn == 0) || (nn == 0) != (nb == 0))
    fail(-1, 16,
         "point, node and block counts disagree about an empty tree (points " +
             std::to_string(t.points) + ", nodes " + std::to_string(nn) + ", blocks " +
             std::to_string(nb) + ")");
  if (t.attributes & ~uint32_t(7)) fail(-1, 24, "unknown attribute bits");
  if (t.params.block_points == 0) fail(-1, 28, "block_points is 0");
  if (t.params.chunk_points == 0 || t.params.chunk_points > kMaxChunkPoints)
    fail(-1, 32, "chunk_points out of range 1..2^24");
  if (t.params.order_leaf_points == 0) fail(-1, 36, "order_leaf_points is 0");
  if (nn == 0) return;
  if (nn != 2 * nb - 1)
    fail(-1, 56,
         "node count " + std::to_string(nn) + " is not 2 x blocks - 1 (" + std::to_string(nb) +
             " blocks)");
  std::vector<uint8_t> referenced(nn, 0);
  for (size_t i = 0; i < nn; ++i) {
    const BlockNode& d = t.nodes[i];
    const auto id = int64_t(i);
    for (int k = 0; k < 3; ++k) {
      if (!std::isfinite(d.box.lo[k]) || !std::isfinite(d.box.hi[k]) || d.box.lo[k] > d.box.hi[k])
        fail(id, kLo, "box is not finite or has lo > hi");
    }
    if (d.begin >= d.end || d.end > t.points)
      fail(id, kBegin,
           "point range [" + std::to_string(d.begin) + ", " + std::to_string(d.end) +
               ") is empty or beyond " + std::to_string(t.points) + " points");
    if (i == 0) {
      if (d.parent != -1) fail(id, kParent, "root has a parent");
      if (d.begin != 0 || d.end != t.points) fail(id, kBegin, "root does not cover every point");
    } else if (!referenced[i]) {
      fail(id, kParent, "node is no child of an earlier node");
    }
    if (d.axis == -1) {
      if (d.left != -1 || d.right != -1) fail(id, kLeft, "block node has children");
      if (d.block < 0 || size_t(d.block) >= nb || t.blocks[size_t(d.block)] != i)
        fail(id, kBlock, "block id does not match the block table");
      if (d.count() > t.params.block_points)
        fail(id, kBegin,
             "block holds " + std::to_string(d.count()) + " points, more than " +
                 std::to_string(t.params.block_points));
      if (d.split != 0) fail(id, kSplit, "block node has a split value");
    } else {
      if (d.axis < 0 || d.axis > 2) fail(id, kAxis, "axis " + std::to_string(d.axis));
      if (d.block != -1) fail(id, kBlock, "inner node has a block id");
      if (d.left != int32_t(i + 1) || d.right <= d.left || size_t(d.right) >= nn)
        fail(id, kLeft, "children are not in depth-first pre-order");
      if (d.count() <= t.params.block_points)
        fail(id, kBegin,
             "inner node of " + std::to_string(d.count()) +
                 " points (at most block_points must be a block)");
      const BlockNode& l = t.nodes[size_t(d.left)];
      const BlockNode& r = t.nodes[size_t(d.right)];
      if (referenced[size_t(d.left)] || referenced[size_t(d.right)])
        fail(id, kLeft, "child referenced twice");
      referenced[size_t(d.left)] = referenced[size_t(d.right)] = 1;
      if (l.parent != int32_t(i) || r.parent != int32_t(i))
        fail(id, kLeft, "children do not name this node as parent");
      const uint64_t n = d.count();
      if (l.begin != d.begin || l.end != r.begin || r.end != d.end || l.count() != n - n / 2)
        fail(id, kBegin, "children do not split the range as ceil(n/2) + floor(n/2)");
      if (!std::isfinite(d.split)) fail(id, kSplit, "split is not finite");
      Box3 u = l.box;
      u.add(r.box);
      for (int k = 0; k < 3; ++k)
        if (u.lo[k] != d.box.lo[k] || u.hi[k] != d.box.hi[k])
          fail(id, kLo, "box is not the union of its children's boxes");
    }
  }
  uint64_t expect = 0;
  for (size_t b = 0; b < nb; ++b) {
    const uint64_t at = node_offset(nn) + 4 * b;
    if (t.blocks[b] >= nn) fail(-1, at, "block " + std::to_string(b) + ": node id out of range");
    const BlockNode& d = t.nodes[t.blocks[b]];
    if (d.axis != -1 || d.block != int32_t(b))
      fail(-1, at, "block " + std::to_string(b) + ": node is not that block");
    if (d.begin != expect)
      fail(-1, at, "block " + std::to_string(b) + ": ranges are not contiguous and ascending");
    expect = d.end;
  }
  if (expect != t.points) fail(-1, node_offset(nn), "blocks do not cover every point");
}

std::vector<uint8_t> serialize(const BlockTree& t) {
  const size_t nn = t.nodes.size(), nb = t.blocks.size();
  std::vector<uint8_t> out(kHeaderBytes + kNodeBytes * nn + 4 * nb + kTrailerBytes, 0);
  std::memcpy(out.data(), kMagic, 8);
  put<uint32_t>(out, 8, kBlockTreeVersion);
  put<uint32_t>(out, 12, kHeaderBytes);
  put<uint64_t>(out, 16, t.points);
  put<uint32_t>(out, 24, t.attributes);
  put<uint32_t>(out, 28, t.params.block_points);
  put<uint32_t>(out, 32, t.params.chunk_points);
  put<uint32_t>(out, 36, t.params.order_leaf_points);
  put<uint64_t>(out, 40, t.store_id);
  put<uint64_t>(out, 48, t.source_store_id);
  put<uint32_t>(out, 56, uint32_t(nn));
  put<uint32_t>(out, 60, uint32_t(nb));
  put<uint32_t>(out, 64, kNodeBytes);
  put<uint32_t>(out, 68, 0);
  for (size_t i = 0; i < nn; ++i) {
    const BlockNode& d = t.nodes[i];
    const size_t o = node_offset(i);
    for (int k = 0; k < 3; ++k) {
      put<double>(out, o + kLo + 8 * k, d.box.lo[k]);
      put<double>(out, o + kHi + 8 * k, d.box.hi[k]);
    }
    put<double>(out, o + kSplit, d.split);
    put<uint64_t>(out, o + kBegin, d.begin);
    put<uint64_t>(out, o + kEnd, d.end);
    put<int32_t>(out, o + kAxis, d.axis);
    put<int32_t>(out, o + kLeft, d.left);
    put<int32_t>(out, o + kRight, d.right);
    put<int32_t>(out, o + kParent, d.parent);
    put<int32_t>(out, o + kBlock, d.block);
    put<uint32_t>(out, o + kNodeReserved, 0);
  }
  for (size_t b = 0; b < nb; ++b) put<uint32_t>(out, node_offset(nn) + 4 * b, t.blocks[b]);
  put<uint64_t>(out, out.size() - 8, xxh64(out.data(), out.size() - 8, 0));
  return out;
}

}  // namespace

uint32_t BlockTree::block_of(uint64_t index) const {
  if (index >= points)
    throw Error("block_of: point " + std::to_string(index) + " beyond " + std::to_string(points) +
                " points");
  // First block whose end is beyond `index`.
  const auto it = std::upper_bound(blocks.begin(), blocks.end(), index,
                                   [&](uint64_t i, uint32_t node) { return i < nodes[node].end; });
  return uint32_t(it - blocks.begin());
}

std::vector<std::pair<uint32_t, uint32_t>> BlockTree::adjacent_blocks(double tolerance) const {
  std::vector<std::pair<uint32_t, uint32_t>> pairs;
  if (nodes.empty()) return pairs;
  const auto near = [tolerance](const Box3& a, const Box3& b) {
    for (int k = 0; k < 3; ++k)
      if (a.lo[k] - b.hi[k] > tolerance || b.lo[k] - a.hi[k] > tolerance) return false;
    return true;
  };
  // Dual descent: a (left side) and b (right side) are disjoint subtrees. Node boxes nest,
  // so a pair of subtrees farther apart than `tolerance` holds no adjacent pair.
  std::function<void(uint32_t, uint32_t)> pair_up = [&](uint32_t a, uint32_t b) {
    const BlockNode& na = nodes[a];
    const BlockNode& nb = nodes[b];
    if (!near(na.box, nb.box)) return;
    if (na.is_block() && nb.is_block()) {
      const auto x = uint32_t(na.block), y = uint32_t(nb.block);
      pairs.emplace_back(std::min(x, y), std::max(x, y));
      return;
    }
    // Descend the larger side (by point count) so both shrink together.
    if (nb.is_block() || (!na.is_block() && na.count() >= nb.count())) {
      pair_up(uint32_t(na.left), b);
      pair_up(uint32_t(na.right), b);
    } else {
      pair_up(a, uint32_t(nb.left));
      pair_up(a, uint32_t(nb.right));
    }
  };
  for (uint32_t i = 0; i < nodes.size(); ++i)
    if (!nodes[i].is_block()) pair_up(uint32_t(nodes[i].left), uint32_t(nodes[i].right));
  std::sort(pairs.begin(), pairs.end());
  return pairs;
}

void validate_block_tree(const BlockTree& tree, const std::string& name) {
  check_tree(tree, [&](int64_t node, uint64_t field, const std::string& what) {
    if (node < 0) throw FormatError::in_file(name, what);
    throw FormatError::in_file(name, "node " + std::to_string(node) + " (field at +" +
                                         std::to_string(field) + "): " + what);
  });
}

void write_block_tree(const BlockTree& tree, const std::string& path) {
  validate_block_tree(tree, path);
  const std::vector<uint8_t> bytes = serialize(tree);
  fileio::AtomicFile f(path);
  f.write(bytes.data(), bytes.size());
  f.commit();
}

BlockTree read_block_tree(const std::string& path) {
  const uint64_t size = fileio::file_size(path);
  const auto fail = [&](uint64_t offset, const std::string& what) {
    throw FormatError::at_offset(path, offset, what);
  };
  if (size < 12) fail(0, "truncated block tree file (" + std::to_string(size) + " bytes)");
  if (size > kHeaderBytes + kMaxNodes * (kNodeBytes + 4) + kTrailerBytes)
    fail(0, "block tree file too large (" + std::to_string(size) + " bytes)");
  std::vector<uint8_t> d(size);
  {
    const int fd = fileio::open_for_read(path);
    try {
      fileio::pread_all(fd, d.data(), d.size(), 0, path);
    } catch (...) {
      fileio::close_fd(fd);
      throw;
    }
    fileio::close_fd(fd);
  }
  const uint8_t* p = d.data();
  if (std::memcmp(p, kMagic, 8) != 0) fail(0, "bad magic: not a specstream block tree file");
  const uint32_t version = get<uint32_t>(p, 8);
  if (version != kBlockTreeVersion)
    fail(8, "unsupported block tree format version " + std::to_string(version));
  if (size < kHeaderBytes + kTrailerBytes)
    fail(size, "truncated block tree file (" + std::to_string(size) + " bytes, header needs " +
                   std::to_string(kHeaderBytes + kTrailerBytes) + ")");
  const uint64_t nn = get<uint32_t>(p, 56), nb = get<uint32_t>(p, 60);
  const uint64_t expect = kHeaderBytes + kNodeBytes * nn + 4 * nb + kTrailerBytes;
  if (size < expect)
    fail(size, "truncated block tree file (" + std::to_string(size) + " bytes, " +
                   std::to_string(nn) + " nodes and " + std::to_string(nb) + " blocks need " +
                   std::to_string(expect) + ")");
  if (size > expect)
    fail(expect, "unexpected trailing bytes (" + std::to_string(size - expect) + ")");
  const uint64_t stored = get<uint64_t>(p, size - 8);
  const uint64_t computed = xxh64(p, size - 8, 0);
  if (stored != computed)
    fail(size - 8, "block tree checksum mismatch (stored " + hex(stored) + ", computed " +
                       hex(computed) + ")");
  if (get<uint32_t>(p, 12) != kHeaderBytes) fail(12, "header_bytes is not 72");
  if (get<uint32_t>(p, 64) != kNodeBytes) fail(64, "node_bytes is not 96");
  if (get<uint32_t>(p, 68) != 0) fail(68, "reserved header field is not zero");

  BlockTree t;
  t.points = get<uint64_t>(p, 16);
  t.attributes = get<uint32_t>(p, 24);
  t.params.block_points = get<uint32_t>(p, 28);
  t.params.chunk_points = get<uint32_t>(p, 32);
  t.params.order_leaf_points = get<uint32_t>(p, 36);
  t.store_id = get<uint64_t>(p, 40);
  t.source_store_id = get<uint64_t>(p, 48);
  t.nodes.resize(nn);
  t.blocks.resize(nb);
  for (size_t i = 0; i < nn; ++i) {
    BlockNode& n = t.nodes[i];
    const size_t o = node_offset(i);
    for (int k = 0; k < 3; ++k) {
      n.box.lo[k] = get<double>(p, o + kLo + 8 * k);
      n.box.hi[k] = get<double>(p, o + kHi + 8 * k);
    }
    n.split = get<double>(p, o + kSplit);
    n.begin = get<uint64_t>(p, o + kBegin);
    n.end = get<uint64_t>(p, o + kEnd);
    n.axis = get<int32_t>(p, o + kAxis);
    n.left = get<int32_t>(p, o + kLeft);
    n.right = get<int32_t>(p, o + kRight);
    n.parent = get<int32_t>(p, o + kParent);
    n.block = get<int32_t>(p, o + kBlock);
    if (get<uint32_t>(p, o + kNodeReserved) != 0)
      fail(o + kNodeReserved, "node " + std::to_string(i) + ": reserved field is not zero");
  }
  for (size_t b = 0; b < nb; ++b) t.blocks[b] = get<uint32_t>(p, node_offset(nn) + 4 * b);
  check_tree(t, [&](int64_t node, uint64_t field, const std::string& what) {
    if (node < 0) fail(field, what);
    fail(node_offset(size_t(node)) + field, "node " + std::to_string(node) + ": " + what);
  });
  return t;
}

}  // namespace specstream::bsp
