// The thin C++ API: ids, round trips in physical units, classic fragmentation, bus budget, fuzz.
// Conventions: node ids 1..31 (COMMAND node 0 = broadcast), links 0..7 per node; physical units
// as in the DBC (m/s^2, rad/s, uT, us). What this proves:
//   - ids round-trip through makeId/classify and out-of-range nodes/links are refused;
//   - RAW/STATE/STATUS/COMMAND/ACK/SYNC survive pack -> unpack within half an LSB;
//   - classic RAW sends only fresh magnetometer fragments and the header first;
//   - the worst-case bus budget matches shared/budget_vectors.txt (also read by pytest);
//   - 100k random frames (ids, lengths, FD/classic mix-ups, bytes) never crash a decoder.
#include <doctest/doctest.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <random>
#include <sstream>
#include <string>

#include <generated/linkfuse_can.h>
#include <generated/signal_table.hpp>
#include <linkfuse/protocol/protocol.hpp>

using namespace linkfuse::proto;

TEST_CASE("ids: makeId and classify agree for every node and link; bad addresses are refused") {
  int bad = 0;
  for (int node = 1; node <= 31; ++node)
    for (int link = 0; link < 8; ++link) {
      const FrameAddress a = classify(makeId(Kind::kRaw, std::uint8_t(node), std::uint8_t(link)));
      bad += (a.kind == Kind::kRaw && a.node == node && a.link == link) ? 0 : 1;
      const FrameAddress b = classify(makeId(Kind::kStatus, std::uint8_t(node)));
      bad += (b.kind == Kind::kStatus && b.node == node) ? 0 : 1;
    }
  CHECK(bad == 0);
  CHECK(makeId(Kind::kRaw, 0, 0) == 0);
  CHECK(makeId(Kind::kRaw, 32, 0) == 0);
  CHECK(makeId(Kind::kRaw, 1, 8) == 0);
  CHECK(makeId(Kind::kCommand, 0) == LINKFUSE_COMMAND_BASE_ID);  // broadcast
  CHECK(classify(0x7ff).kind == Kind::kUnknown);
  CHECK(classify(LINKFUSE_STATUS_BASE_ID).kind == Kind::kUnknown);  // no node 0 heartbeat
  // Arbitration: SYNC beats STATE beats RAW beats COMMAND/ACK/STATUS.
  CHECK(makeId(Kind::kSync, 1) < makeId(Kind::kState, 1));
  CHECK(makeId(Kind::kState, 31) < makeId(Kind::kRaw, 1, 0));
  CHECK(makeId(Kind::kRawFrag, 31, 7) < makeId(Kind::kCommand, 0));
  CHECK(makeId(Kind::kAck, 31) < makeId(Kind::kStatus, 1));
}

TEST_CASE("RAW round-trips over CAN FD within half an LSB, flags and wrap included") {
  RawSample s;
  s.seq = 65535;
  s.sample_time_us = 4294967295u;
  s.flags = kRawAccelSaturated | kRawMagBnoStale | kRawHighgPresent | kRawTimeUnsynced;
  const float acc[3] = {-156.9f, 12.345f, 9.80665f}, gyr[3] = {-34.9f, 0.0011f, 30.0f};
  for (int a = 0; a < 3; ++a) {
    s.accel_m_s2[a] = acc[a];
    s.gyro_rad_s[a] = gyr[a];
    s.mag_bno_uT[a] = 20.0f * (a - 1);
    s.mag_a_uT[a] = -1600.0f + 1000.0f * a;
    s.mag_b_uT[a] = 33.33f * a;
    s.highg_m_s2[a] = -1900.0f + 1500.0f * a;
  }
  CanFrame f;
  REQUIRE(packRawFd(s, 5, 1, f));
  CHECK(f.id == 0x100 + 8 * 5 + 1);
  CHECK(f.fd);
  CHECK(f.len == 48);
  RawSample r;
  REQUIRE(unpackRawFd(f, r));
  CHECK(r.seq == s.seq);
  CHECK(r.sample_time_us == s.sample_time_us);
  CHECK(r.flags == s.flags);
  double worst = 0;
  for (int a = 0; a < 3; ++a) {
    worst = std::max(worst, std::fabs(r.accel_m_s2[a] - s.accel_m_s2[a]) / 0.005);
    worst = std::max(worst, std::fabs(r.gyro_rad_s[a] - s.gyro_rad_s[a]) / (0.5 * 0.0625 * M_PI / 180));
    worst = std::max(worst, std::fabs(r.mag_a_uT[a] - s.mag_a_uT[a]) / 0.025);
    worst = std::max(worst, std::fabs(r.highg_m_s2[a] - s.highg_m_s2[a]) / (0.5 * 0.049 * 9.80665));
  }
  CHECK(worst <= 1.001);  // in half-LSBs (float rounding of the inputs allowed)
}

TEST_CASE("classic RAW: header first, stale magnetometers and absent high-g not sent") {
  RawSample s;
  s.seq = 0x1abc;
  s.flags = kRawMagBnoStale | kRawMagBStale;
  CanFrame frames[7];
  const int n = packRawClassic(s, 2, 1, frames);
  CHECK(n == 4);  // header, accel, gyro, mag A
  int expect[] = {0, 1, 2, 4};
  for (int i = 0; i < n; ++i) {
    linkfuse_can_raw_frag_t m;
    REQUIRE(linkfuse_can_raw_frag_unpack(&m, frames[i].data, 8) == 0);
    CHECK(m.frag == expect[i]);
    CHECK(m.seq12 == 0xabc);
    CHECK(frames[i].id == 0x200 + 8 * 2 + 1);
    CHECK_FALSE(frames[i].fd);
  }
  s.flags = kRawHighgPresent;
  CHECK(packRawClassic(s, 2, 1, frames) == 7);
}

TEST_CASE("STATE round-trips over FD (blocks of 6) and classic (one fragment per joint)") {
  StateSample s;
  s.seq = 4097;
  s.time_us = 123456;
  s.status = 0x1234;
  s.n_joints = 8;
  for (int j = 0; j < 8; ++j) {
    s.angle_rad[j] = -3.0f + 0.7f * j;
    s.rate_rad_s[j] = -60.0f + 15.0f * j;
    s.angle_std_rad[j] = 0.001f * (j + 1);
    s.rate_std_rad_s[j] = 0.01f * (j + 1);
  }
  CanFrame fd[3];
  REQUIRE(packStateFd(s, 4, fd) == 2);
  StateSample r;
  REQUIRE(unpackStateFd(fd[0], r));
  REQUIRE(unpackStateFd(fd[1], r));
  CHECK(r.n_joints == 8);
  CHECK(r.status == 0x1234);
  double worst_angle = 0, worst_rate = 0;
  for (int j = 0; j < 8; ++j) {
    worst_angle = std::max(worst_angle, double(std::fabs(r.angle_rad[j] - s.angle_rad[j])));
    worst_rate = std::max(worst_rate, double(std::fabs(r.rate_rad_s[j] - s.rate_rad_s[j])));
  }
  CHECK(worst_angle <= 0.5e-4 + 1e-6);
  CHECK(worst_rate <= 0.001 + 1e-5);
  CanFrame cl[kMaxJoints + 1];
  CHECK(packStateClassic(s, 4, cl) == 9);
  s.n_joints = 15;
  CHECK(packStateFd(s, 4, fd) == 0);  // more than the protocol carries: refused
}

TEST_CASE("STATUS, COMMAND, ACK and SYNC round-trip") {
  Status s;
  s.node_id = 7;
  s.fw_major = 1;
  s.fw_minor = 2;
  s.fw_patch = 3;
  s.mode = 1;
  s.temperature_C = -12;
  s.config_hash = 0xdeadbeef;
  s.link_mask = 0x3;
  s.n_joints = 2;
  s.uptime_ms = 123456789;
  s.sample_rate_hz = 1000;
  s.samples_taken = 4000000000u;
  s.samples_dropped = 65535;
  s.i2c_errors = 17;
  CanFrame pages[kStatusPages];
  REQUIRE(packStatus(s, pages) == kStatusPages);
  Status r;
  for (auto& p : pages) CHECK(unpackStatusPage(p, r) >= 0);
  CHECK(r.node_id == 7);
  CHECK(r.temperature_C == -12);
  CHECK(r.config_hash == 0xdeadbeef);
  CHECK(r.samples_taken == 4000000000u);
  CHECK(r.samples_dropped == 65535);
  CHECK(r.i2c_errors == 17);
  Command c{std::uint8_t(Opcode::kSetRate), 9, 1000, 0}, rc;
  CanFrame f;
  REQUIRE(packCommand(c, 0, f));
  REQUIRE(unpackCommand(f, rc));
  CHECK(rc.opcode == c.opcode);
  CHECK(rc.arg == 1000);
  Ack a{std::uint8_t(Opcode::kSetRate), 9, std::uint8_t(AckResult::kRefusedStreaming), 0x1234}, ra;
  REQUIRE(packAck(a, 7, f));
  REQUIRE(unpackAck(f, ra));
  CHECK(ra.result == a.result);
  CHECK(ra.value == 0x1234);
  Sync y{0xffffffffu, 42}, ry;
  REQUIRE(packSync(y, f));
  REQUIRE(unpackSync(f, ry));
  CHECK(ry.counter == 0xffffffffu);
}

TEST_CASE("bus budget (worst-case stuffing) matches shared/budget_vectors.txt") {
  std::ifstream in("shared/budget_vectors.txt");
  REQUIRE(in);
  std::string line;
  int n = 0;
  while (std::getline(in, line)) {
    if (line.empty() || line[0] == '#') continue;
    std::istringstream ss(line);
    BusConfig c;
    int fd, highg;
    double expect;
    ss >> fd >> c.nominal_bps >> c.data_bps >> c.links >> c.sample_rate_hz >> c.mag_fresh_fraction >> highg >>
        c.state_joints >> c.state_rate_hz >> c.nodes >> c.status_rate_hz >> c.sync_rate_hz >> expect;
    c.fd = fd != 0;
    c.highg = highg != 0;
    INFO(line);
    CHECK(busLoadWorst(c) == doctest::Approx(expect).epsilon(1e-9));
    ++n;
  }
  CHECK(n >= 4);
  CHECK(classicFrameBitsWorst(8) == 135);  // the textbook worst case of a full classic frame
  CHECK(fdLength(38) == 48);
  CHECK(fdLength(65) == -1);
}

TEST_CASE("fuzz: 100k random frames never crash the decoders") {
  std::mt19937 rng(3);
  std::uniform_int_distribution<int> id(0, 0x7ff), len(0, 64), byte(0, 255), coin(0, 1);
  int decoded = 0;
  alignas(8) unsigned char msg[1024];
  for (int k = 0; k < 100000; ++k) {
    CanFrame f;
    // Bias towards our own ids so the message decoders, not just classify, see the garbage.
    f.id = coin(rng) ? std::uint32_t(id(rng)) : std::uint32_t(0x100 + id(rng) % 0x100);
    f.len = std::uint8_t(len(rng));
    f.fd = coin(rng);
    for (auto& b : f.data) b = std::uint8_t(byte(rng));
    RawSample r;
    StateSample st;
    Status s;
    Command c;
    Ack a;
    Sync y;
    decoded += unpackRawFd(f, r) + unpackStateFd(f, st) + (unpackStatusPage(f, s) >= 0) +
               unpackCommand(f, c) + unpackAck(f, a) + unpackSync(f, y);
    const auto& m = linkfuse::proto::generated::kMessages[k % linkfuse::proto::generated::kNumMessages];
    (void)m.unpack(msg, f.data, f.len);  // the generated unpack with any length
  }
  MESSAGE("random frames accepted by some decoder: " << decoded);
  CHECK(decoded > 0);
}
