// Sensor-mount firmware entry point (Teensy 4.1 and Feather M4 CAN): one image per board; the
// mount's identity and the rig configuration come from storage (set over CAN COMMAND), defaults
// compiled in (linkfuse::app::NodeConfig).
//
// Loop: feed the watchdog, service the CAN controller, handle received frames, serve the newest
// timer tick (sample, RAW, and on the fusion node the filter step and STATE), STATUS at 5 Hz.
// The tick time is latched by the timer interrupt, so a late loop does not shift timestamps; a
// loop later than a whole period counts the lost ticks as dropped samples in STATUS.
#include "platform/platform.hpp"

#include <Arduino.h>

#include <new>

namespace {

using namespace linkfuse;

constexpr std::uint32_t kWatchdogMs = 1000;  // WDOG1's resolution is 0.5 s
constexpr std::uint32_t kStatusPeriodMs = 200;

app::Node* g_node = nullptr;
alignas(app::Node) unsigned char g_node_storage[sizeof(app::Node)];  // placement: no heap
std::uint16_t g_timer_rate_hz = 0;
std::uint32_t g_last_status_ms = 0;
std::uint32_t g_can_config_hash = 0;

std::uint32_t canConfigKey(const app::NodeConfig& c) {
  return c.nominal_bps ^ (c.data_bps * 2654435761u) ^ (c.fd ? 1u : 0u);
}

}  // namespace

void setup() {
  const std::uint8_t cause = platform::resetCause();
  platform::begin();
  g_node = new (g_node_storage) app::Node(platform::sensors(), platform::can(), platform::clock(), platform::storage());
  g_node->begin(cause);
  platform::beginSensors(g_node->config().local_links);
  platform::configureCan(g_node->config());
  g_can_config_hash = canConfigKey(g_node->config());
  g_timer_rate_hz = g_node->config().rate_hz;
  platform::startSampleTimer(g_timer_rate_hz);
  platform::watchdogBegin(kWatchdogMs);
  g_node->heartbeat();
}

void loop() {
  platform::watchdogFeed();
  platform::serviceCan();
  g_node->poll();

  std::uint32_t tick_us = 0, ticks = 0;
  if (platform::takeTick(tick_us, ticks)) {
    g_node->tick(tick_us);
    if (ticks > 1) g_node->missedTicks(ticks - 1);
  }

  // Configuration changes (only accepted while idle) that need the hardware re-armed.
  const app::NodeConfig& c = g_node->config();
  if (c.rate_hz != g_timer_rate_hz) {
    g_timer_rate_hz = c.rate_hz;
    platform::startSampleTimer(g_timer_rate_hz);
  }
  if (canConfigKey(c) != g_can_config_hash) {
    g_can_config_hash = canConfigKey(c);
    platform::configureCan(c);
  }

  const std::uint32_t now_ms = platform::millisNow();
  if (now_ms - g_last_status_ms >= kStatusPeriodMs) {
    g_last_status_ms = now_ms;
    g_node->heartbeat();
  }
  if (g_node->rebootRequested()) {
    delay(5);  // let the ACK leave the controller
    platform::reboot();
  }
}
