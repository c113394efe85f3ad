// Teensy 4.1: CAN FD on CAN3 (FlexCAN_T4FD), configuration in the emulated EEPROM, WDOG1,
// IntervalTimer (PIT) for the sample tick.
#if defined(__IMXRT1062__)
#include "platform.hpp"

#include <linkfuse/app/can_ring.hpp>
#include <linkfuse/app/config_blob.hpp>

#include <Arduino.h>
#include <FlexCAN_T4.h>
#include <IntervalTimer.h>
#include <avr/eeprom.h>


namespace linkfuse::platform {
namespace {

using app::CanRing;
using app::ConfigBlob;

// RX ring filled in the CAN interrupt, TX overflow queue for bursts (STATUS pages, fragments).
CanRing<128> g_rx;
CanRing<32> g_tx_backlog;
FlexCAN_T4FD<CAN3, RX_SIZE_16, TX_SIZE_16> g_can3;
std::uint32_t g_bus_off_count = 0;
bool g_was_bus_off = false;
std::uint32_t g_bus_off_since_ms = 0;
app::NodeConfig g_can_cfg{};

void onFrame(const CANFD_message_t& m) {  // interrupt context (events() is never called)
  if (m.flags.extended) return;           // our protocol uses 11-bit ids only
  proto::CanFrame f;
  f.id = m.id;
  f.fd = m.edl;
  f.len = m.len > 64 ? 64 : m.len;
  for (int i = 0; i < f.len; ++i) f.data[i] = m.buf[i];
  g_rx.push(f);  // full: the frame is lost and counted by the ring
}

bool writeFrame(const proto::CanFrame& f) {
  CANFD_message_t m;
  m.id = f.id;
  m.edl = f.fd;
  m.brs = f.fd;
  m.len = f.len;
  for (int i = 0; i < f.len; ++i) m.buf[i] = f.data[i];
  return g_can3.write(m) == 1;
}

void startCan(const app::NodeConfig& c) {
  g_can3.begin();
  CANFD_timings_t t;
  t.clock = CLK_24MHz;
  t.baudrate = double(c.nominal_bps);
  t.baudrateFD = double(c.fd ? c.data_bps : c.nominal_bps);
  t.propdelay = 190;  // ns: transceiver loop delay (TJA1051-class) for the TDC
  t.bus_length = 1;
  t.sample = 80;  // % sample point (CiA 601 recommends 75-87.5 % nominal)
  g_can3.setRegions(64);
  g_can3.setBaudRate(t);
  // Half the mailboxes receive (all on 11-bit ids), half transmit.
  for (int mb = 0; mb < 7; ++mb) g_can3.setMB(FLEXCAN_MAILBOX(mb), RX, STD);
  g_can3.setMBFilter(ACCEPT_ALL);
  g_can3.onReceive(onFrame);
  g_can3.enableMBInterrupts();
  g_can_cfg = c;
}

std::uint8_t faultConfinement() { return std::uint8_t(FLEXCAN_ESR_get_fault_code(FLEXCANb_ESR1(CAN3))); }

class FdCan : public app::CanPort {
 public:
  bool send(const proto::CanFrame& f) override {
    if (!g_tx_backlog.empty()) return g_tx_backlog.push(f);  // keep the order
    if (writeFrame(f)) return true;
    return g_tx_backlog.push(f);
  }
  bool receive(proto::CanFrame& f) override { return g_rx.pop(f); }
  std::uint32_t busErrors() const override {
    const std::uint32_t ecr = FLEXCANb_ECR(CAN3);
    return (ecr & 0xff) + ((ecr >> 8) & 0xff) + g_rx.lost();  // TEC + REC + RX ring overflows
  }
  std::uint32_t busOffCount() const override { return g_bus_off_count; }
};

class Eeprom : public app::Storage {
 public:
  bool load(app::NodeConfig& c) override {
    ConfigBlob b;
    eeprom_read_block(&b, reinterpret_cast<const void*>(0), sizeof b);
    return b.unpack(c);
  }
  bool save(const app::NodeConfig& c) override {
    const ConfigBlob b = ConfigBlob::pack(c);
    eeprom_write_block(&b, reinterpret_cast<void*>(0), sizeof b);
    ConfigBlob back;
    eeprom_read_block(&back, reinterpret_cast<const void*>(0), sizeof back);
    app::NodeConfig check;
    return back.unpack(check) && check.hash() == c.hash();
  }
};

FdCan g_can_port;
Eeprom g_storage;
IntervalTimer g_timer;

}  // namespace

void begin() {}

app::CanPort& can() { return g_can_port; }
app::Storage& storage() { return g_storage; }

void configureCan(const app::NodeConfig& c) { startCan(c); }

void serviceCan() {
  const bool bus_off = faultConfinement() >= CAN_ERROR_BUS_OFF;
  if (bus_off && !g_was_bus_off) {
    ++g_bus_off_count;
    g_bus_off_since_ms = millis();
  }
  // FlexCAN recovers by itself after 128 x 11 recessive bits (BOFFREC clear); if it stays off
  // (a stuck controller), restart it.
  if (bus_off && millis() - g_bus_off_since_ms > 100) {
    startCan(g_can_cfg);
    g_bus_off_since_ms = millis();
  }
  g_was_bus_off = bus_off;
  proto::CanFrame f;
  while (g_tx_backlog.peek(f) && writeFrame(f)) g_tx_backlog.drop();
}

void startSampleTimer(std::uint32_t rate_hz) {
  g_timer.end();
  g_timer.priority(32);  // above USB and CAN: the tick time is latched when it happens
  g_timer.begin(tickInterrupt, 1000000.0f / float(rate_hz));
}

void watchdogBegin(std::uint32_t timeout_ms) {
  // WDOG1: timeout (WT + 1) * 0.5 s; WDE cannot be cleared again once set (i.MX RT1060 RM 59.6).
  CCM_CCGR3 |= CCM_CCGR3_WDOG1(CCM_CCGR_ON);
  std::uint32_t wt = timeout_ms / 500;
  if (wt > 0) --wt;
  if (wt > 255) wt = 255;
  WDOG1_WMCR = 0;  // no power-down counter
  WDOG1_WCR = WDOG_WCR_WDE | WDOG_WCR_WDT | WDOG_WCR_SRE | WDOG_WCR_WT(wt);
  watchdogFeed();
}

void watchdogFeed() {
  WDOG1_WSR = 0x5555;
  WDOG1_WSR = 0xAAAA;
}

std::uint8_t resetCause() {
  const std::uint32_t srsr = SRC_SRSR;
  SRC_SRSR = srsr;  // write 1 to clear, so the next boot reports its own cause
  if (srsr & (SRC_SRSR_WDOG_RST_B | SRC_SRSR_WDOG3_RST_B)) return kWatchdog;
  if (srsr & SRC_SRSR_LOCKUP_SYSRESETREQ) return kCommand;  // REBOOT (or a lockup)
  if (srsr & SRC_SRSR_IPP_RESET_B) return kPowerOn;
  return kOther;
}

void reboot() {
  SCB_AIRCR = 0x05FA0004;  // SYSRESETREQ
  for (;;) {
  }
}

}  // namespace linkfuse::platform
#endif
