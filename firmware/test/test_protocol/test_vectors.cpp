// Shared test vectors (shared/protocol_vectors.txt) through the generated C codec.
// Conventions: a vector is NAME ID LENGTH HEX | signal=physical ...; ids carry node/link offsets.
// What this proves: for every message and mux value the C side (cantools-generated pack/unpack
// and encode/decode with --use-round) turns the vector's physical values into exactly its bytes,
// and its bytes back into exactly its physical values — the same file pytest checks the host with.
#include <doctest/doctest.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <generated/signal_table.hpp>
#include <linkfuse/protocol/protocol.hpp>

using namespace linkfuse::proto;
namespace gen = linkfuse::proto::generated;

namespace {

struct Vector {
  std::string name;
  std::uint32_t id = 0;
  int length = 0;
  std::vector<std::uint8_t> bytes;
  std::vector<std::pair<std::string, double>> values;
  int line = 0;
};

std::string vectorsPath() {
  for (const char* p : {"shared/protocol_vectors.txt", "../shared/protocol_vectors.txt",
                        "../../shared/protocol_vectors.txt"}) {
    std::ifstream f(p);
    if (f) return p;
  }
  return "";
}

std::vector<Vector> loadVectors() {
  std::vector<Vector> out;
  std::ifstream in(vectorsPath());
  std::string line;
  int no = 0;
  while (std::getline(in, line)) {
    ++no;
    if (line.empty() || line[0] == '#') continue;
    std::istringstream ss(line);
    Vector v;
    std::string id, hex, bar;
    ss >> v.name >> id >> v.length >> hex >> bar;
    v.id = std::uint32_t(std::stoul(id, nullptr, 16));
    for (std::size_t i = 0; i + 1 < hex.size(); i += 2)
      v.bytes.push_back(std::uint8_t(std::stoul(hex.substr(i, 2), nullptr, 16)));
    std::string kv;
    while (ss >> kv) {
      const auto eq = kv.find('=');
      v.values.emplace_back(kv.substr(0, eq), std::stod(kv.substr(eq + 1)));
    }
    v.line = no;
    out.push_back(v);
  }
  return out;
}

const gen::MessageEntry* findMessage(const std::string& name) {
  for (std::size_t i = 0; i < gen::kNumMessages; ++i)
    if (name == gen::kMessages[i].name) return &gen::kMessages[i];
  return nullptr;
}

const gen::SignalEntry* findSignal(const gen::MessageEntry& m, const std::string& name) {
  for (std::size_t i = 0; i < m.n_signals; ++i)
    if (name == m.signals[i].name) return &m.signals[i];
  return nullptr;
}

}  // namespace

TEST_CASE("the vector file is found and covers every message of the DBC") {
  const auto vs = loadVectors();
  REQUIRE(vs.size() > 100);
  for (std::size_t i = 0; i < gen::kNumMessages; ++i) {
    bool seen = false;
    for (const auto& v : vs) seen = seen || v.name == gen::kMessages[i].name;
    INFO(gen::kMessages[i].name);
    CHECK(seen);
  }
}

TEST_CASE("C pack of the vectors' physical values gives the vectors' bytes") {
  const auto vs = loadVectors();
  int bad = 0, checked = 0;
  std::string first_bad;
  alignas(8) unsigned char msg[1024];
  for (const auto& v : vs) {
    const auto* m = findMessage(v.name);
    if (!m) { ++bad; continue; }
    std::memset(msg, 0, sizeof msg);
    for (const auto& kv : v.values) {
      const auto* s = findSignal(*m, kv.first);
      if (!s) { ++bad; first_bad = v.name + "." + kv.first; continue; }
      s->set(msg, kv.second);
    }
    std::uint8_t out[64] = {};
    const int n = m->pack(out, msg, sizeof out);
    const bool ok = n == v.length && std::memcmp(out, v.bytes.data(), std::size_t(v.length)) == 0;
    if (!ok && first_bad.empty()) first_bad = "line " + std::to_string(v.line) + " " + v.name;
    bad += ok ? 0 : 1;
    ++checked;
  }
  INFO("checked " << checked << " vectors; first mismatch: " << first_bad);
  CHECK(checked == int(vs.size()));
  CHECK(bad == 0);
}

TEST_CASE("C unpack of the vectors' bytes gives the vectors' physical values") {
  const auto vs = loadVectors();
  int bad = 0;
  std::string first_bad;
  alignas(8) unsigned char msg[1024];
  for (const auto& v : vs) {
    const auto* m = findMessage(v.name);
    REQUIRE(m);
    std::memset(msg, 0, sizeof msg);
    if (m->unpack(msg, v.bytes.data(), v.bytes.size()) != 0) { ++bad; continue; }
    for (const auto& kv : v.values) {
      const auto* s = findSignal(*m, kv.first);
      const double got = s ? s->get(msg) : NAN;
      if (!(std::fabs(got - kv.second) <= 1e-9 * std::max(1.0, std::fabs(kv.second)))) {
        if (first_bad.empty())
          first_bad = "line " + std::to_string(v.line) + " " + kv.first + " got " + std::to_string(got);
        ++bad;
      }
    }
  }
  INFO("first mismatch: " << first_bad);
  CHECK(bad == 0);
}

TEST_CASE("every vector's id classifies to its message") {
  const auto vs = loadVectors();
  int bad = 0;
  for (const auto& v : vs) {
    const FrameAddress a = classify(v.id);
    const char* expect = nullptr;
    switch (a.kind) {
      case Kind::kSync: expect = "SYNC"; break;
      case Kind::kState: expect = "STATE"; break;
      case Kind::kStateFrag: expect = "STATE_FRAG"; break;
      case Kind::kRaw: expect = "RAW"; break;
      case Kind::kRawFrag: expect = "RAW_FRAG"; break;
      case Kind::kCommand: expect = "COMMAND"; break;
      case Kind::kAck: expect = "ACK"; break;
      case Kind::kStatus: expect = "STATUS"; break;
      default: break;
    }
    bad += (expect && v.name == expect) ? 0 : 1;
  }
  CHECK(bad == 0);
}
