// Virtual mount: the mount application (firmware/lib/linkfuse_app) on a PC, with sensors fed
// from a simulated sensor stream and a CAN transport that runs here: the program is an slcan
// adapter on a pseudo-terminal (CANable-2 style: t/d/b frames, O/C/S/Y commands) and the bus
// behind it, carrying one mount per link (node i+1 = link i; node 1 is the fusion node).
//
//   pio run -e virtual_mount
//   .pio/build/virtual_mount/program --sensors stream.txt      # prints the pty path, then runs
//   python host/capture.py --interface slcan --channel /dev/pts/N --start ...
//
// It runs as fast as the host reads (the pty's flow control), which may be slower than real time:
// the frames carry their own timestamps.
#include <fcntl.h>
#include <poll.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <string>
#include <vector>

#include <linkfuse/app/node.hpp>

using namespace linkfuse;
using namespace linkfuse::app;

namespace {

constexpr int kMaxLinks = 2;

struct Tick {
  std::uint32_t t_us = 0;
  SensorReading link[kMaxLinks];
};

struct StreamSensors : SensorPort {
  const Tick* tick = nullptr;
  int link_index = 0;  // the chain link this mount carries
  bool dead = false;   // fault injection: the sensors stop answering
  std::uint32_t errors = 0;
  void read(int, SensorReading& out) override {
    if (!dead) {
      out = tick->link[link_index];
      return;
    }
    out = SensorReading{};  // nothing read: every chip flagged, counted as bus errors
    out.flags = linkfuse::proto::kRawFaultBno | linkfuse::proto::kRawFaultMagA | linkfuse::proto::kRawFaultMagB |
                linkfuse::proto::kRawMagBnoStale | linkfuse::proto::kRawMagAStale | linkfuse::proto::kRawMagBStale;
    errors += 3;
  }
  std::uint32_t i2cErrors() const override { return errors; }
};

// Frames between the mounts, the host side of the adapter, and the pty.
struct Bus {
  std::deque<CanFrame> pending;  // sent by a mount, to be delivered to the others and the host
};

struct MountCan : CanPort {
  Bus* bus = nullptr;
  std::deque<CanFrame> rx;
  bool send(const CanFrame& f) override {
    bus->pending.push_back(f);
    return true;
  }
  bool receive(CanFrame& f) override {
    if (rx.empty()) return false;
    f = rx.front();
    rx.pop_front();
    return true;
  }
  std::uint32_t busErrors() const override { return 0; }
};

int fdLengthCode(int len) {
  static const int kLen[] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64};
  for (int c = 0; c < 16; ++c)
    if (kLen[c] >= len) return c;
  return 15;
}

std::string toSlcan(const CanFrame& f) {
  char buf[160];
  int n;
  if (f.fd) {
    n = std::snprintf(buf, sizeof buf, "b%03X%X", unsigned(f.id), unsigned(fdLengthCode(f.len)));
  } else {
    n = std::snprintf(buf, sizeof buf, "t%03X%u", unsigned(f.id), unsigned(f.len));
  }
  std::string s(buf, std::size_t(n));
  for (int i = 0; i < f.len; ++i) {
    std::snprintf(buf, sizeof buf, "%02X", f.data[i]);
    s += buf;
  }
  s += '\r';
  return s;
}

bool fromSlcan(const std::string& line, CanFrame& f) {
  static const int kLen[] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64};
  if (line.size() < 5 || (line[0] != 't' && line[0] != 'd' && line[0] != 'b')) return false;
  f = CanFrame{};
  f.id = std::uint32_t(std::strtoul(line.substr(1, 3).c_str(), nullptr, 16));
  const int code = int(std::strtoul(line.substr(4, 1).c_str(), nullptr, 16));
  f.fd = line[0] != 't';
  f.len = std::uint8_t(f.fd ? kLen[code & 15] : (code > 8 ? 8 : code));
  if (line.size() < std::size_t(5 + 2 * f.len)) return false;
  for (int i = 0; i < f.len; ++i) f.data[i] = std::uint8_t(std::strtoul(line.substr(5 + 2 * i, 2).c_str(), nullptr, 16));
  return true;
}

std::vector<Tick> loadStream(const char* path, int& links) {
  std::vector<Tick> ticks;
  FILE* fp = std::fopen(path, "r");
  if (!fp) {
    std::fprintf(stderr, "virtual_mount: cannot open %s: %s\n", path, std::strerror(errno));
    std::exit(2);
  }
  char line[8192];
  links = 0;
  while (std::fgets(line, sizeof line, fp)) {
    if (line[0] == '#') {
      std::sscanf(line, "# linkfuse sensor stream: %*d ticks, %d links", &links);
      continue;
    }
    if (links < 1 || links > kMaxLinks) {
      std::fprintf(stderr, "virtual_mount: %s: need a header with 1..%d links\n", path, kMaxLinks);
      std::exit(2);
    }
    Tick t;
    char* p = line;
    t.t_us = std::uint32_t(std::strtoul(p, &p, 10));
    for (int i = 0; i < links; ++i) {
      float* dst[5] = {t.link[i].accel_m_s2, t.link[i].gyro_rad_s, t.link[i].mag_bno_uT, t.link[i].mag_a_uT,
                       t.link[i].mag_b_uT};
      for (auto* d : dst)
        for (int a = 0; a < 3; ++a) d[a] = std::strtof(p, &p);
      t.link[i].flags = std::uint16_t(std::strtoul(p, &p, 10));
    }
    ticks.push_back(t);
  }
  std::fclose(fp);
  return ticks;
}

}  // namespace

int main(int argc, char** argv) {
  const char* stream = nullptr;
  double idle_exit_s = 5.0;
  // Fault injection for the SIL tests.
  int drop_every = 0;                      // drop every k-th frame on the transport
  int stop_node = 0, stop_tick = -1;       // node NODE goes silent (killed) at tick TICK
  int dead_node = 0, dead_tick = -1;       // node NODE's sensors stop answering at tick TICK
  for (int i = 1; i + 1 < argc; ++i) {
    if (!std::strcmp(argv[i], "--sensors")) stream = argv[++i];
    else if (!std::strcmp(argv[i], "--idle-exit")) idle_exit_s = std::atof(argv[++i]);
    else if (!std::strcmp(argv[i], "--drop-every")) drop_every = std::atoi(argv[++i]);
    else if (!std::strcmp(argv[i], "--kill-node")) std::sscanf(argv[++i], "%d:%d", &stop_node, &stop_tick);
    else if (!std::strcmp(argv[i], "--sensor-dead")) std::sscanf(argv[++i], "%d:%d", &dead_node, &dead_tick);
  }
  if (!stream) {
    std::fprintf(stderr, "usage: %s --sensors STREAM.txt [--idle-exit SECONDS]\n", argv[0]);
    return 2;
  }
  int links = 0;
  const std::vector<Tick> ticks = loadStream(stream, links);
  const int master = posix_openpt(O_RDWR | O_NOCTTY);
  if (master < 0 || grantpt(master) || unlockpt(master)) {
    std::perror("virtual_mount: pty");
    return 1;
  }
  std::printf("%s\n", ptsname(master));
  std::fflush(stdout);

  Bus bus;
  ManualClock clock;
  StreamSensors sensors[kMaxLinks];
  MountCan cans[kMaxLinks];
  MemoryStorage storage[kMaxLinks];
  std::vector<Node*> nodes;
  for (int i = 0; i < links; ++i) {
    sensors[i].link_index = i;
    cans[i].bus = &bus;
    storage[i].saved.node_id = std::uint8_t(i + 1);
    storage[i].saved.fusion = i == 0;
    storage[i].saved.timing_master = i == 0;  // node 1 sends SYNC, as on the rig
    storage[i].saved.nodes_on_bus = std::uint8_t(links);
    storage[i].has = true;
    nodes.push_back(new Node(sensors[i], cans[i], clock, storage[i]));  // once, at start-up
    nodes.back()->begin();
  }
  std::string inbuf;
  bool open = false;
  std::size_t next = 0;
  std::uint32_t last_status_us = 0;
  int idle_polls = 0;
  auto writeAll = [&](const std::string& s) {
    std::size_t off = 0;
    while (off < s.size()) {
      const ssize_t w = write(master, s.data() + off, s.size() - off);
      if (w < 0) {
        if (errno == EINTR || errno == EAGAIN) continue;
        return false;
      }
      off += std::size_t(w);
    }
    return true;
  };
  long transported = 0;
  auto deliver = [&]() {  // mount frames: to the other mounts and out through the adapter
    while (!bus.pending.empty()) {
      const CanFrame f = bus.pending.front();
      bus.pending.pop_front();
      for (int i = 0; i < links; ++i) cans[i].rx.push_back(f);
      if (!open) continue;
      if (drop_every > 0 && ++transported % drop_every == 0) continue;  // lost on the transport
      if (!writeAll(toSlcan(f))) std::exit(0);  // the host closed the port
    }
    for (Node* n : nodes) n->poll();
  };
  for (;;) {
    pollfd pfd{master, POLLIN, 0};
    bool streaming_now = false;
    for (Node* n : nodes) streaming_now = streaming_now || n->streaming();
    const int pr = poll(&pfd, 1, open && streaming_now && next < ticks.size() ? 0 : 50);
    if (pr > 0 && (pfd.revents & POLLIN)) {
      char buf[512];
      const ssize_t n = read(master, buf, sizeof buf);
      if (n > 0) {
        inbuf.append(buf, std::size_t(n));
        std::size_t pos;
        while ((pos = inbuf.find('\r')) != std::string::npos) {
          const std::string line = inbuf.substr(0, pos);
          inbuf.erase(0, pos + 1);
          if (line == "O") open = true;
          else if (line == "C") open = false;
          CanFrame f;
          if (fromSlcan(line, f)) {
            for (int i = 0; i < links; ++i) cans[i].rx.push_back(f);
            for (Node* nd : nodes) nd->poll();
          } else if (!line.empty()) {
            writeAll("\r");  // slcan: acknowledge a command
          }
        }
      }
    }
    deliver();
    const bool any_streaming = [&] {
      for (Node* n : nodes)
        if (n->streaming()) return true;
      return false;
    }();
    if (open && any_streaming && next < ticks.size()) {
      const Tick& t = ticks[next++];
      clock.now_us = t.t_us;
      for (int i = 0; i < links; ++i) sensors[i].tick = &t;
      if (dead_node >= 1 && dead_node <= links && int(next) == dead_tick + 1) sensors[dead_node - 1].dead = true;
      auto alive = [&](int i) { return !(stop_node == i + 1 && int(next) > stop_tick); };
      if (next == 1 || t.t_us - last_status_us >= 500000u) {
        last_status_us = t.t_us;
        for (int i = 0; i < links; ++i)
          if (alive(i)) nodes[std::size_t(i)]->heartbeat();
      }
      // Node 1 (the timing master) first: its SYNC reaches the others before they sample.
      for (int i = 0; i < links; ++i) {
        if (alive(i)) nodes[std::size_t(i)]->tick();
        if (i == 0) deliver();
      }
      deliver();
      idle_polls = 0;
    } else if (open && !any_streaming && next == 0) {
      // before START: heartbeats so the host can discover the mounts
      static int hb = 0;
      if (++hb % 10 == 0) {
        for (Node* n : nodes) n->heartbeat();
        deliver();
      }
    } else if (next >= ticks.size()) {
      if (++idle_polls * 0.05 > idle_exit_s) break;  // the stream is over and the host is quiet
    }
  }
  for (Node* n : nodes) delete n;
  return 0;
}
