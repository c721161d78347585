// Resumable point writers: every output format (PLY binary/ascii with and without a known
// count, XYZ/PTS/CSV, LAS, point store) checkpointed at any point, "killed" with more work
// done after the checkpoint, and resumed from the blob must commit a file byte-identical to
// an uninterrupted write. Also: damaged blobs and temporaries, blobs from another writer, an
// fsync failing during a checkpoint, and PointReader::skip against reading and discarding.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <random>

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/io/point_stream.hpp"
#include "process_temp_dir.hpp"

namespace fs = std::filesystem;
using namespace specstream;

namespace {

constexpr uint32_t kAttrs = kAttrNormal | kAttrColor | kAttrIntensity;

std::string temp_root() {
  // Memory-backed when possible: the damage tests rewrite a file many times.
  static const specstream::test_support::ProcessTempDir root("specstream_writer_resume_");
  return root.path();
}

std::string fresh_dir(const std::string& name) {
  const std::string d = temp_root() + "/" + name;
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

std::string read_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

std::vector<Point> cloud(size_t n, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-100, 100);
  std::normal_distribution<double> g;
  std::vector<Point> pts(n);
  for (Point& q : pts) {
    for (double& c : q.p) c = u(rng);
    double n0 = g(rng), n1 = g(rng), n2 = g(rng);
    const double l = std::sqrt(n0 * n0 + n1 * n1 + n2 * n2) + 1e-300;
    q.n[0] = float(n0 / l), q.n[1] = float(n1 / l), q.n[2] = float(n2 / l);
    q.intensity = float(rng() % 65536);
    for (auto& c : q.rgb) c = uint8_t(rng());
  }
  return pts;
}

// Everything an output consists of: the file, or a store directory's two files.
std::string output_bytes(const std::string& path) {
  if (fs::is_directory(path))
    return read_bytes(path + "/manifest.bin") + "|" + read_bytes(path + "/points.bin");
  return read_bytes(path);
}

size_t entries(const std::string& dir) {
  size_t n = 0;
  for ([[maybe_unused]] const auto& e : fs::directory_iterator(dir)) ++n;
  return n;
}

struct Case {
  const char* name;
  const char* ext;
  bool ascii;
  bool known_count;
  size_t points;
};

const Case kCases[] = {
    {"ply-binary", ".ply", false, true, 10000},
    {"ply-binary-nocount", ".ply", false, false, 10000},
    {"ply-ascii", ".ply", true, true, 6000},
    {"ply-ascii-nocount", ".ply", true, false, 6000},
    {"xyz", ".xyz", false, false, 6000},
    {"pts", ".pts", false, true, 6000},
    {"csv", ".csv", false, false, 6000},
    // Past the LAS writer's in-memory batch (65536), so the spool is in play.
    {"las", ".las", false, true, 70000},
    {"las-nocount", ".las", false, false, 70000},
    {"store", ".store", false, true, 70000},
};

io::WriteOptions options_for(const Case& c, const std::string& temp) {
  io::WriteOptions o;
  o.ascii = c.ascii;
  o.attributes = kAttrs;
  o.comments = {"resume test"};
  o.temp_path = temp;
  return o;
}

std::optional<uint64_t> count_for(const Case& c) {
  return c.known_count ? std::optional<uint64_t>(c.points) : std::nullopt;
}

void write_range(io::PointWriter& w, const std::vector<Point>& pts, size_t from, size_t to,
                 std::mt19937_64& rng) {
  while (from < to) {
    const size_t k = std::min<size_t>(to - from, 1 + rng() % 9000);
    w.write(pts.data() + from, k);
    from += k;
  }
}

std::string reference(const Case& c, const std::vector<Point>& pts) {
  const std::string dir = fresh_dir(std::string("ref-") + c.name);
  const std::string out = dir + "/ref" + c.ext;
  auto w = io::create_point_writer(out, options_for(c, ""), count_for(c));
  w->write(pts.data(), pts.size());
  w->commit();
  return output_bytes(out);
}

}  // namespace

TEST(WriterResume, EveryFormatSplitAnywhere) {
  for (const Case& c : kCases) {
    const std::vector<Point> pts = cloud(c.points, 11);
    const std::vector<Point> junk = cloud(1500, 12);
    const std::string ref = reference(c, pts);
    ASSERT_GT(ref.size(), c.points) << c.name;
    const size_t n = c.points;
    std::vector<size_t> splits = {0, 1, n / 3, n - 1, n};
    if (n > 65536) splits.push_back(65536);
    std::mt19937_64 rng(std::hash<std::string>()(c.name));
    splits.push_back(rng() % (n + 1));
    for (size_t split : splits) {
      for (bool lost : {false, true}) {
        const std::string what = std::string(c.name) + " split " + std::to_string(split) +
                                 (lost ? " with lost work" : "");
        const std::string dir = fresh_dir("split");
        const std::string out = dir + "/out" + c.ext, temp = dir + "/out.part";
        const io::WriteOptions o = options_for(c, temp);
        std::string state;
        {
          auto w = io::create_point_writer(out, o, count_for(c));
          write_range(*w, pts, 0, split, rng);
          state = w->checkpoint();
          if (lost) {
            // Work after the journaled checkpoint, made durable by a checkpoint the job never
            // recorded: the resumed writer must cut it off.
            const size_t k = std::min(junk.size(), n - split);
            w->write(junk.data(), k);
            (void)w->checkpoint();
          }
          w->abandon();
        }
        ASSERT_FALSE(fs::exists(out)) << what;
        ASSERT_TRUE(fs::exists(temp)) << what << ": abandon() removed the temporary";
        auto w = io::resume_point_writer(out, o, count_for(c), state);
        write_range(*w, pts, split, n, rng);
        w->commit();
        EXPECT_TRUE(output_bytes(out) == ref) << what << ": output differs from the reference";
        EXPECT_EQ(entries(dir), 1u) << what << ": temporaries left behind";
      }
    }
  }
}

TEST(WriterResume, ResumeTwiceAndDefaultTemporary) {
  // Empty temp_path: the default "<path>.tmp.<pid>" name, resumable within the process.
  for (const Case& c : kCases) {
    const std::vector<Point> pts = cloud(c.points, 21);
    const std::string ref = reference(c, pts);
    const std::string dir = fresh_dir("twice");
    const std::string out = dir + "/out" + c.ext;
    const io::WriteOptions o = options_for(c, "");
    std::mt19937_64 rng(4);
    auto w = io::create_point_writer(out, o, count_for(c));
    size_t at = 0;
    for (size_t stop : {c.points / 4, c.points / 2 + 3}) {
      write_range(*w, pts, at, stop, rng);
      const std::string state = w->checkpoint();
      w->abandon();
      at = stop;
      w = io::resume_point_writer(out, o, count_for(c), state);
    }
    write_range(*w, pts, at, c.points, rng);
    w->commit();
    EXPECT_TRUE(output_bytes(out) == ref) << c.name;
    EXPECT_EQ(entries(dir), 1u) << c.name;
  }
}

TEST(WriterResume, StateFromAnotherWriterOrDamagedIsRefused) {
  const std::vector<Point> pts = cloud(500, 31);
  const std::string dir = fresh_dir("foreign");
  std::vector<std::pair<const Case*, std::string>> states;
  for (const Case& c : kCases) {
    const std::string out = dir + "/" + c.name + c.ext;
    auto w = io::create_point_writer(out, options_for(c, out + ".part"), count_for(c));
    w->write(pts.data(), 300);
    states.emplace_back(&c, w->checkpoint());
    w->abandon();
  }
  for (const auto& [c, state] : states) {
    const std::string out = dir + "/" + c->name + c->ext;
    const io::WriteOptions o = options_for(*c, out + ".part");
    // Another format's blob.
    const std::string& other = states[(&states.front().second == &state) ? 1 : 0].second;
    EXPECT_THROW(io::resume_point_writer(out, o, count_for(*c), other), FormatError) << c->name;
    // Other options (a different point count or attributes).
    if (c->known_count) {
      EXPECT_THROW(io::resume_point_writer(out, o, uint64_t(c->points + 1), state), FormatError)
          << c->name;
    }
    io::WriteOptions o2 = o;
    o2.attributes = kAttrNormal;
    EXPECT_THROW(io::resume_point_writer(out, o2, count_for(*c), state), FormatError) << c->name;
    // Damaged blobs.
    std::mt19937_64 rng(9);
    for (int i = 0; i < 20; ++i) {
      std::string bad = state;
      bad[rng() % bad.size()] ^= char(1 << (rng() % 8));
      try {
        io::resume_point_writer(out, o, count_for(*c), bad);
        ADD_FAILURE() << c->name << ": a damaged checkpoint was accepted";
      } catch (const FormatError& e) {
        EXPECT_NE(std::string(e.what()).find("checkpoint: "), std::string::npos) << e.what();
      }
    }
    EXPECT_THROW(io::resume_point_writer(out, o, count_for(*c), state.substr(0, 10)), FormatError);
  }
}

TEST(WriterResume, TruncatedTemporaryIsAClearError) {
  const std::vector<Point> pts = cloud(70000, 41);
  for (const Case& c : kCases) {
    const std::string dir = fresh_dir("trunc");
    const std::string out = dir + "/out" + c.ext, temp = dir + "/out.part";
    const io::WriteOptions o = options_for(c, temp);
    auto w = io::create_point_writer(out, o, count_for(c));
    w->write(pts.data(), 1000);
    const std::string state = w->checkpoint();
    w->abandon();
    // The file holding the durable bytes: the temporary, the LAS spool, or the store's data.
    std::string victim = temp;
    if (std::string(c.ext) == ".las") victim = temp + ".spool";
    if (std::string(c.ext) == ".store") victim = temp + "/points.bin.tmp";
    ASSERT_TRUE(fs::exists(victim)) << c.name;
    fs::resize_file(victim, fs::file_size(victim) - 7);
    try {
      io::resume_point_writer(out, o, count_for(c), state);
      ADD_FAILURE() << c.name << ": a truncated temporary was accepted";
    } catch (const FormatError& e) {
      EXPECT_NE(std::string(e.what()).find(victim), std::string::npos) << e.what();
    }
  }
}

TEST(WriterResume, FsyncFailureDuringCheckpoint) {
  for (const Case& c : kCases) {
    const std::vector<Point> pts = cloud(c.points, 51);
    const std::string ref = reference(c, pts);
    const std::string dir = fresh_dir("fsync");
    const std::string out = dir + "/out" + c.ext, temp = dir + "/out.part";
    const io::WriteOptions o = options_for(c, temp);
    std::string good;
    std::mt19937_64 rng(6);
    const size_t a = c.points / 5, b = c.points - c.points / 5;
    {
      auto w = io::create_point_writer(out, o, count_for(c));
      write_range(*w, pts, 0, a, rng);
      good = w->checkpoint();
      write_range(*w, pts, a, b, rng);
      fileio::arm_fault(fileio::Op::Fsync, 1);
      try {
        (void)w->checkpoint();
        ADD_FAILURE() << c.name << ": the injected fsync failure was not reported";
      } catch (const IoError& e) {
        EXPECT_NE(std::string(e.what()).find(temp), std::string::npos) << e.what();
      }
      fileio::disarm_faults();
      w->abandon();
    }
    auto w = io::resume_point_writer(out, o, count_for(c), good);
    write_range(*w, pts, a, c.points, rng);
    w->commit();
    EXPECT_TRUE(output_bytes(out) == ref) << c.name;
  }
}

TEST(ReaderSkip, SkipEqualsReadAndDiscard) {
  const std::vector<Point> pts = cloud(30000, 61);
  for (const char* ext : {".ply", ".xyz", ".las", ".pts"}) {
    const std::string path = fresh_dir("skip") + "/in" + ext;
    io::WriteOptions o;
    o.attributes = kAttrs;
    auto w = io::create_point_writer(path, o, pts.size());
    w->write(pts.data(), pts.size());
    w->commit();
    std::vector<Point> all;
    {
      auto r = io::open_point_reader(path);
      std::vector<Point> buf(7000);
      while (size_t k = r->read(buf.data(), buf.size())) all.insert(all.end(), buf.begin(), buf.begin() + k);
    }
    ASSERT_EQ(all.size(), pts.size()) << ext;
    for (uint64_t k : {uint64_t(0), uint64_t(1), uint64_t(4095), uint64_t(4096), uint64_t(12345),
                       uint64_t(29999), uint64_t(30000), uint64_t(1) << 40}) {
      auto r = io::open_point_reader(path);
      r->skip(k);
      std::vector<Point> rest, buf(3000);
      while (size_t got = r->read(buf.data(), buf.size()))
        rest.insert(rest.end(), buf.begin(), buf.begin() + got);
      const size_t expect = size_t(std::min<uint64_t>(k, all.size()));
      ASSERT_EQ(rest.size(), all.size() - expect) << ext << " skip " << k;
      for (size_t i = 0; i < rest.size(); ++i) {
        ASSERT_EQ(std::memcmp(rest[i].p, all[expect + i].p, sizeof rest[i].p), 0)
            << ext << " skip " << k << " point " << i;
      }
    }
  }
}

namespace {

void flip_bit_at(const std::string& path, uint64_t offset, int bit = 3) {
  std::fstream f(path, std::ios::in | std::ios::out | std::ios::binary);
  f.seekg(static_cast<std::streamoff>(offset));
  char c = 0;
  f.read(&c, 1);
  c = static_cast<char>(c ^ (1 << bit));
  f.seekp(static_cast<std::streamoff>(offset));
  f.write(&c, 1);
}

}  // namespace

// A bit flipped in the durable prefix of the temporary while the job was stopped (the text or
// PLY body has no checksums of its own; the LAS spool neither) is refused on resume with a
// FormatError naming the file, and the temporary is left as it was: flipping the bit back makes
// the same state resume to a byte-identical output. A bit flipped after the durable prefix (in
// work the checkpoint does not cover) is cut off and does not matter.
TEST(WriterResume, BitFlippedInTheDurablePrefixIsRefused) {
  int refused = 0, tried = 0;
  for (const Case& c : kCases) {
    const bool is_store = std::string(c.ext) == ".store";
    const size_t n = c.points;
    const std::vector<Point> pts = cloud(n, 71);
    const std::vector<Point> junk = cloud(500, 72);
    const std::string ref = reference(c, pts);
    // A store resume re-checks whole chunks only, so the prefix must hold a full chunk.
    const size_t split = is_store ? 66000 : n / 2;
    const std::string dir = fresh_dir("flip");
    const std::string out = dir + "/out" + c.ext, temp = dir + "/out.part";
    const io::WriteOptions o = options_for(c, temp);
    std::string victim = temp;
    if (std::string(c.ext) == ".las") victim = temp + ".spool";
    if (is_store) victim = temp + "/points.bin.tmp";
    std::mt19937_64 rng(std::hash<std::string>()(c.name) + 1);
    std::string state;
    uint64_t durable = 0;
    {
      auto w = io::create_point_writer(out, o, count_for(c));
      write_range(*w, pts, 0, split, rng);
      state = w->checkpoint();
      durable = fs::file_size(victim);
      w->write(junk.data(), std::min(junk.size(), n - split));
      (void)w->checkpoint();  // lost work, durable beyond the journaled checkpoint
      w->abandon();
    }
    const uint64_t size_before = fs::file_size(victim);
    // (The store's lost work stays in its unfinished chunk: nothing after the prefix.)
    if (!is_store) {
      ASSERT_GT(size_before, durable) << c.name;
    }
    // Early (a header byte), in the middle, and the last durable byte.
    for (uint64_t at : {uint64_t(5), durable / 2, durable - 1}) {
      if (is_store && at != durable / 2) continue;  // the store's chunk layout: a chunk byte
      ++tried;
      flip_bit_at(victim, at);
      try {
        io::resume_point_writer(out, o, count_for(c), state);
        ADD_FAILURE() << c.name << ": a bit flipped at byte " << at << " of " << durable
                      << " durable bytes was not noticed";
      } catch (const FormatError& e) {
        ++refused;
        const std::string msg = e.what();
        EXPECT_NE(msg.find(victim), std::string::npos) << msg;
        if (!is_store) {
          EXPECT_NE(msg.find("changed since the checkpoint"), std::string::npos) << msg;
        }
      }
      EXPECT_EQ(fs::file_size(victim), size_before) << c.name << ": a refused resume cut the file";
      flip_bit_at(victim, at);  // undo
    }
    // Damage after the durable prefix is cut off: the resume is accepted and the output exact.
    if (!is_store) flip_bit_at(victim, durable + (size_before - durable) / 2);
    auto w = io::resume_point_writer(out, o, count_for(c), state);
    write_range(*w, pts, split, n, rng);
    w->commit();
    EXPECT_TRUE(output_bytes(out) == ref) << c.name << ": output differs from the reference";
    EXPECT_EQ(entries(dir), 1u) << c.name;
  }
  std::printf("%d of %d flipped bits in durable prefixes refused on resume\n", refused, tried);
  EXPECT_EQ(refused, tried);
}

// AtomicFile's checkpoint hash: equal to xxh64 of the durable bytes whatever the mix of
// buffered, unbuffered and appending pwrite() calls; checkpoints never read the file back
// (O(bytes written) in all); one read of the prefix on a checked reopen.
TEST(AtomicFileHash, CheckpointHashIsTheHashOfTheDurableBytesWithoutRereading) {
  const std::string dir = fresh_dir("afhash");
  const std::string final_path = dir + "/f.bin", temp = dir + "/f.part";
  std::mt19937_64 rng(81);
  std::string data(3u << 20, '\0');
  for (char& ch : data) ch = char(rng());
  fileio::disarm_faults();  // resets the operation counts
  uint64_t at = 0, checkpoints = 0;
  {
    fileio::AtomicFile f(final_path, 1 << 16, temp);
    while (at < data.size()) {
      const size_t k = std::min<size_t>(data.size() - at, rng() % 3 ? rng() % 5000 : rng() % 200000);
      if (rng() % 7 == 0)
        f.pwrite(data.data() + at, k, at);  // at the end: extends the hashed prefix
      else
        f.write(data.data() + at, k);
      at += k;
      if (rng() % 4 == 0) {
        const uint64_t size = f.checkpoint();
        ++checkpoints;
        ASSERT_EQ(size, at);
        ASSERT_TRUE(f.durable().hash.has_value());
        ASSERT_EQ(*f.durable().hash, xxh64(data.data(), at, 0)) << "after " << at << " bytes";
      }
    }
    (void)f.checkpoint();
    EXPECT_EQ(fileio::op_count(fileio::Op::Read), 0u) << "a checkpoint read the file back";
    f.abandon();
  }
  std::printf("%llu checkpoints over %zu bytes, 0 bytes read back\n",
              static_cast<unsigned long long>(checkpoints), data.size());
  const fileio::AtomicFile::Durable d{data.size(), xxh64(data.data(), data.size(), 0)};
  fileio::disarm_faults();
  auto f = fileio::AtomicFile::reopen(final_path, temp, d, 1 << 20);
  EXPECT_EQ(fileio::op_count(fileio::Op::Read), 3u) << "one read of the 3 MiB prefix, 1 MiB at a time";
  f->write("tail", 4);
  (void)f->checkpoint();
  const std::string all = data + "tail";
  ASSERT_TRUE(f->durable().hash.has_value());
  EXPECT_EQ(*f->durable().hash, xxh64(all.data(), all.size(), 0));
  f->commit();
  EXPECT_TRUE(read_bytes(final_path) == all);
}

// pwrite() into bytes already hashed (header patching): a small file is re-hashed once at the
// next checkpoint and checked as usual; above kRehashLimit the checkpoint records no hash and
// a reopen cannot check the prefix (and says nothing).
TEST(AtomicFileHash, PatchingTheHeaderBeforeACheckpoint) {
  const std::string dir = fresh_dir("afpatch");
  for (uint64_t size : {uint64_t(100000), fileio::AtomicFile::kRehashLimit + 4096}) {
    const std::string final_path = dir + "/f.bin", temp = dir + "/f.part";
    std::string data(size, 'a');
    fileio::AtomicFile::Durable d;
    {
      fileio::AtomicFile f(final_path, 1 << 20, temp);
      f.write(data.data(), data.size());
      f.pwrite("HEAD", 4, 0);
      data.replace(0, 4, "HEAD");
      (void)f.checkpoint();
      d = f.durable();
      f.abandon();
    }
    const bool small = size <= fileio::AtomicFile::kRehashLimit;
    ASSERT_EQ(d.hash.has_value(), small) << size;
    if (small) {
      EXPECT_EQ(*d.hash, xxh64(data.data(), data.size(), 0));
    }
    flip_bit_at(temp, size / 2);
    if (small) {
      EXPECT_THROW(fileio::AtomicFile::reopen(final_path, temp, d), FormatError);
    } else {
      auto f = fileio::AtomicFile::reopen(final_path, temp, d);  // unchecked, as documented
      EXPECT_FALSE(f->durable().hash.has_value());
      f->abandon();
    }
    fs::remove(temp);
  }
}
