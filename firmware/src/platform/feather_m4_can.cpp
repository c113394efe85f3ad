// Adafruit Feather M4 CAN (SAME51): classic CAN on CAN1 through Adafruit's CANSAME5x driver
// (the board's transceiver; the driver has no CAN FD), configuration in a flash row
// (FlashStorage), WDT through Adafruit_SleepyDog, TC3 for the sample tick.
//
// Limits of this board, reported rather than hidden: classic CAN carries a RAW sample in 4-6
// frames, so the bus budget allows about 590 Hz per link for two links at 1 Mbit/s (the node
// refuses more); CANSAME5x transmits from one buffer and waits for each frame, so sending costs
// loop time (~130 us per frame at 1 Mbit/s), which is counted as missed ticks if it overruns.
#if defined(__SAMD51__)
#include "platform.hpp"

#include <linkfuse/app/can_ring.hpp>
#include <linkfuse/app/config_blob.hpp>

#include <Arduino.h>
#include <Adafruit_SleepyDog.h>
#include <CANSAME5x.h>
#include <FlashStorage.h>

// The stored configuration: one flash row (CANSAME5x's global CAN object is on TX PB14 / RX PB15 = CAN1).
FlashStorage(g_flash, linkfuse::app::ConfigBlob);

namespace linkfuse::platform {
namespace {

using app::CanRing;
using app::ConfigBlob;

CanRing<64> g_rx;
std::uint32_t g_bus_off_count = 0;
bool g_was_bus_off = false;

void onPacket(int size) {  // interrupt context
  if (CAN.packetExtended() || CAN.packetRtr()) {
    while (CAN.available()) CAN.read();
    return;
  }
  proto::CanFrame f;
  f.id = std::uint32_t(CAN.packetId());
  f.fd = false;
  f.len = std::uint8_t(size > 8 ? 8 : size);
  for (int i = 0; i < f.len && CAN.available(); ++i) f.data[i] = std::uint8_t(CAN.read());
  g_rx.push(f);
}

class ClassicCan : public app::CanPort {
 public:
  bool send(const proto::CanFrame& f) override {
    if (f.fd || f.len > 8) return false;  // this controller is classic only
    if (!CAN.beginPacket(int(f.id))) return false;
    CAN.write(f.data, f.len);
    return CAN.endPacket() == 1;
  }
  bool receive(proto::CanFrame& f) override { return g_rx.pop(f); }
  std::uint32_t busErrors() const override {
    return CAN1->ECR.bit.TEC + CAN1->ECR.bit.REC + g_rx.lost();
  }
  std::uint32_t busOffCount() const override { return g_bus_off_count; }
};

class Flash : public app::Storage {
 public:
  bool load(app::NodeConfig& c) override { return g_flash.read().unpack(c); }
  bool save(const app::NodeConfig& c) override {
    g_flash.write(ConfigBlob::pack(c));  // one row erase + write (SAMD51 flash: 100k cycles)
    app::NodeConfig check;
    return g_flash.read().unpack(check) && check.hash() == c.hash();
  }
};

ClassicCan g_can_port;
Flash g_storage;

}  // namespace

void begin() {
  pinMode(PIN_CAN_STANDBY, OUTPUT);
  digitalWrite(PIN_CAN_STANDBY, LOW);  // transceiver on
  pinMode(PIN_CAN_BOOSTEN, OUTPUT);
  digitalWrite(PIN_CAN_BOOSTEN, HIGH);  // 5 V for the transceiver
}

app::CanPort& can() { return g_can_port; }
app::Storage& storage() { return g_storage; }

void configureCan(const app::NodeConfig& c) {
  CAN.end();
  CAN.begin(long(c.nominal_bps));
  CAN.onReceive(onPacket);
}

void serviceCan() {
  // CANSAME5x clears INIT after a bus-off on its next send/receive (bus_autorecover); we count.
  const bool bus_off = CAN1->PSR.bit.BO;
  if (bus_off && !g_was_bus_off) ++g_bus_off_count;
  g_was_bus_off = bus_off;
}

void startSampleTimer(std::uint32_t rate_hz) {
  // TC3, 16-bit, match-frequency mode, clocked from GCLK1 (48 MHz in Adafruit's SAMD51 core)
  // divided by 16: 3 MHz, so 10 Hz .. 5 kHz fit the 16-bit period.
  MCLK->APBBMASK.bit.TC3_ = 1;
  GCLK->PCHCTRL[TC3_GCLK_ID].reg = GCLK_PCHCTRL_GEN_GCLK1 | GCLK_PCHCTRL_CHEN;
  while (!(GCLK->PCHCTRL[TC3_GCLK_ID].reg & GCLK_PCHCTRL_CHEN)) {
  }
  TC3->COUNT16.CTRLA.bit.ENABLE = 0;
  while (TC3->COUNT16.SYNCBUSY.bit.ENABLE) {
  }
  TC3->COUNT16.CTRLA.reg = TC_CTRLA_MODE_COUNT16 | TC_CTRLA_PRESCALER_DIV16;
  TC3->COUNT16.WAVE.reg = TC_WAVE_WAVEGEN_MFRQ;
  std::uint32_t period = 3000000u / (rate_hz ? rate_hz : 1u);
  if (period < 2) period = 2;
  if (period > 65536) period = 65536;
  TC3->COUNT16.CC[0].reg = std::uint16_t(period - 1);
  while (TC3->COUNT16.SYNCBUSY.bit.CC0) {
  }
  TC3->COUNT16.INTENSET.reg = TC_INTENSET_MC0;
  NVIC_SetPriority(TC3_IRQn, 0);
  NVIC_EnableIRQ(TC3_IRQn);
  TC3->COUNT16.CTRLA.bit.ENABLE = 1;
  while (TC3->COUNT16.SYNCBUSY.bit.ENABLE) {
  }
}

void watchdogBegin(std::uint32_t timeout_ms) { Watchdog.enable(int(timeout_ms)); }
void watchdogFeed() { Watchdog.reset(); }

std::uint8_t resetCause() {
  const std::uint8_t r = Watchdog.resetCause();  // RSTC->RCAUSE
  if (r & RSTC_RCAUSE_WDT) return kWatchdog;
  if (r & RSTC_RCAUSE_SYST) return kCommand;  // REBOOT: NVIC_SystemReset
  if (r & (RSTC_RCAUSE_BODCORE | RSTC_RCAUSE_BODVDD)) return kBrownout;
  if (r & RSTC_RCAUSE_POR) return kPowerOn;
  return kOther;
}

void reboot() {
  NVIC_SystemReset();
  for (;;) {
  }
}

}  // namespace linkfuse::platform

extern "C" void TC3_Handler() {
  TC3->COUNT16.INTFLAG.reg = TC_INTFLAG_MC0;
  linkfuse::platform::tickInterrupt();
}
#endif
