// The Arduino platform layer: the only code that includes Arduino.h. It implements the
// application's four interfaces (SensorPort, CanPort, Clock, Storage) plus the sample timer,
// watchdog and reset cause for the two boards:
//
//   Teensy 4.1 (__IMXRT1062__)      CAN FD on CAN3 (FlexCAN_T4FD), EEPROM emulation, WDOG1,
//                                   IntervalTimer (PIT)
//   Feather M4 CAN (__SAMD51__)     classic CAN on CAN1 (Adafruit CANSAME5x), FlashStorage, WDT
//                                   (Adafruit_SleepyDog), TC3
//
// Sensors (both boards): per link one BNO055 on I2C in AMG (raw, non-fusion) mode and two
// LIS3MDL on SPI, through the Adafruit BNO055 / LIS3MDL / BusIO libraries.
//
// Include order: the application headers (Eigen) before Arduino.h — Arduino's min/max/abs
// macros break Eigen (../shared/docs/environment.md).
#pragma once

#include <cstdint>

#include <linkfuse/app/node.hpp>

namespace linkfuse::platform {

// Reset cause as STATUS reports it (DBC VAL_ reset_cause).
enum ResetCause : std::uint8_t { kPowerOn = 0, kWatchdog = 1, kCommand = 2, kBrownout = 3, kOther = 4 };

// Hardware set-up at boot. Blocks up to ~1 s per missing BNO055 (the driver waits for its boot);
// sensors that fail are reported per sample and retried while running.
void begin();
// Sensors of the configured links (after the configuration is loaded).
void beginSensors(int links);

app::SensorPort& sensors();
app::CanPort& can();
app::Clock& clock();
app::Storage& storage();

// Applies the CAN bit rates of the configuration (the controller is restarted).
void configureCan(const app::NodeConfig& c);
// Re-arms a bus-off controller that did not recover on its own, flushes the software TX queue.
void serviceCan();

// Sample timer: a hardware timer interrupt calls tickInterrupt(), which latches micros().
void startSampleTimer(std::uint32_t rate_hz);
void tickInterrupt();
// The newest latched tick since the last call: its local time and how many ticks were latched
// in all (more than one: the loop was late and missed some). False when no tick is pending.
bool takeTick(std::uint32_t& local_us, std::uint32_t& ticks);

void watchdogBegin(std::uint32_t timeout_ms);
void watchdogFeed();
std::uint8_t resetCause();
[[noreturn]] void reboot();

std::uint32_t millisNow();

}  // namespace linkfuse::platform
