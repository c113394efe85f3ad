// The portable pieces the board platform layer is built from: the stored configuration record
// (magic, version, size, CRC) and the interrupt-to-loop CAN frame ring.
#include <doctest/doctest.h>

#include <cstring>

#include <linkfuse/app/can_ring.hpp>
#include <linkfuse/app/config_blob.hpp>

using namespace linkfuse;
using namespace linkfuse::app;

TEST_CASE("a stored configuration round-trips; blank, torn, foreign and invalid records are refused") {
  NodeConfig c;
  c.node_id = 3;
  c.rate_hz = 500;
  c.fusion = true;
  c.timing_master = true;
  c.chain_node[1] = 4;
  const ConfigBlob b = ConfigBlob::pack(c);
  NodeConfig out;
  REQUIRE(b.unpack(out));
  CHECK(out.hash() == c.hash());
  CHECK(out.node_id == 3);
  CHECK(out.timing_master);

  ConfigBlob blank;
  std::memset(static_cast<void*>(&blank), 0xFF, sizeof blank);  // erased EEPROM / flash
  CHECK_FALSE(blank.unpack(out));

  unsigned char raw[sizeof(ConfigBlob)];
  std::memcpy(raw, &b, sizeof raw);
  int refused = 0;
  for (std::size_t i = 0; i < sizeof raw; ++i) {  // any single flipped bit
    unsigned char bad[sizeof raw];
    std::memcpy(bad, raw, sizeof raw);
    bad[i] ^= 0x10;
    ConfigBlob t;
    std::memcpy(static_cast<void*>(&t), bad, sizeof t);
    refused += !t.unpack(out);
  }
  CHECK(refused == int(sizeof raw));

  ConfigBlob old = b;
  old.version = ConfigBlob::kVersion - 1;
  old.crc = old.bodyCrc();
  CHECK_FALSE(old.unpack(out));  // an older layout: defaults rather than misread fields

  NodeConfig invalid = c;
  invalid.node_id = 0;
  CHECK_FALSE(ConfigBlob::pack(invalid).unpack(out));
  CHECK(ConfigBlob::crc32("123456789", 9) == 0xCBF43926u);  // the CRC-32 check value
}

TEST_CASE("the CAN ring keeps order, refuses and counts when full, and empties") {
  CanRing<4> ring;
  proto::CanFrame f;
  CHECK(ring.empty());
  CHECK_FALSE(ring.pop(f));
  for (std::uint32_t id = 1; id <= 4; ++id) {
    f.id = id;
    CHECK(ring.push(f));
  }
  f.id = 5;
  CHECK_FALSE(ring.push(f));
  CHECK(ring.lost() == 1);
  CHECK(ring.size() == 4);
  std::uint32_t expect = 1;
  int popped = 0;
  while (ring.pop(f)) {
    CHECK(f.id == expect);
    ++expect;
    ++popped;
  }
  CHECK(popped == 4);
  for (std::uint32_t k = 0; k < 10; ++k) {  // wrap-around
    f.id = 100 + k;
    REQUIRE(ring.push(f));
    REQUIRE(ring.peek(f));
    CHECK(f.id == 100 + k);
    ring.drop();
  }
  CHECK(ring.empty());
}
