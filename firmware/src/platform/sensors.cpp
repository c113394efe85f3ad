// Sensors of one mount: per link a BNO055 (I2C, AMG raw mode) and two LIS3MDL (SPI), read through
// the Adafruit drivers and BusIO.
//
// Settings (why):
//   BNO055 accelerometer ±16 g, 1000 Hz bandwidth: impacts; the widest range and bandwidth of the
//     BMA280 core (BNO055 datasheet, ACC_Config, page 1 register 0x08: range bits 1:0 = 11,
//     bandwidth bits 4:2 = 111).
//   BNO055 gyroscope ±2000 dps, 523 Hz bandwidth (GYR_Config_0 0x0A = 0x00): the widest of both.
//   BNO055 magnetometer 30 Hz, high accuracy (MAG_Config 0x09 = 0x1F): its highest rate; marked
//     stale between its updates.
//   UNIT_SEL (page 0, 0x3B) = 0: m/s^2 (100 LSB per m/s^2), dps (16 LSB per dps); magnetometer
//     16 LSB per uT.
//   LIS3MDL FAST_ODR 1000 Hz (low-power mode), ±4 gauss (6842 LSB/gauss): the Earth field plus
//     steel disturbances fit; the finest resolution. SPI at 10 MHz (datasheet maximum).
//
// A sample at or near full scale is flagged saturated, so the filter leaves it out. A chip that
// does not answer is flagged (fault bit), counted, and retried every kRetryMs; the other chips
// are still read.
//
// Reads are blocking and sequential: one link's BNO055 burst (18 bytes at 400 kHz) takes about
// 0.47 ms and each LIS3MDL burst (7 bytes at 10 MHz) about 8 us, so one link per I2C bus fits a
// 1 kHz tick with room; two links on one mount use both I2C buses (Teensy: Wire, Wire1) and take
// about 1 ms, which limits that mount to about 900 Hz (its missed ticks are counted). Neither
// Teensy's Wire nor the SAMD core offers non-blocking I2C, so the buses are not overlapped.
#include "platform.hpp"

#include <Arduino.h>
#include <SPI.h>
#include <Wire.h>

#include <Adafruit_BNO055.h>
#include <Adafruit_BusIO_Register.h>
#include <Adafruit_I2CDevice.h>
#include <Adafruit_LIS3MDL.h>
#include <Adafruit_SPIDevice.h>

namespace linkfuse::platform {
namespace {

namespace proto = linkfuse::proto;

constexpr std::uint32_t kRetryMs = 500;
constexpr std::uint32_t kSpiHz = 10000000;
constexpr std::uint32_t kI2cHz = 400000;         // BNO055 maximum
constexpr std::uint32_t kBnoMagPeriodUs = 33333;  // 30 Hz
constexpr std::uint32_t kMagCheckMs = 100;        // LIS3MDL WHO_AM_I check period

// Full scale in raw counts and the flagging thresholds (98 % of full scale).
constexpr int kAccelFullScale = 15691;  // 16 g * 9.80665 m/s^2 * 100 LSB
constexpr int kGyroFullScale = 32000;   // 2000 dps * 16 LSB
constexpr int kMagFullScale = 27368;    // 4 gauss * 6842 LSB
constexpr bool nearFullScale(int raw, int full) { return raw >= full * 98 / 100 || raw <= -full * 98 / 100; }

// BNO055 registers (datasheet section 4).
constexpr std::uint8_t kBnoChipId = 0x00, kBnoChipIdValue = 0xA0, kBnoPage = 0x07, kBnoAccelX = 0x08,
                       kBnoUnitSel = 0x3B, kBnoOprMode = 0x3D, kBnoAccConfig = 0x08, kBnoMagConfig = 0x09,
                       kBnoGyrConfig0 = 0x0A, kBnoGyrConfig1 = 0x0B, kBnoModeConfig = 0x00, kBnoModeAmg = 0x07;
// LIS3MDL registers (datasheet section 7).
constexpr std::uint8_t kMagWhoAmI = 0x0F, kMagWhoAmIValue = 0x3D, kMagCtrl1 = 0x20, kMagStatus = 0x27;
constexpr std::uint8_t kSpiRead = 0x80, kSpiAutoIncrement = 0x40;

struct LinkWiring {
  TwoWire* wire;
  std::uint8_t bno_address;
  std::int8_t cs_a, cs_b;  // LIS3MDL chip selects, on SPI
  std::int8_t cs_highg;    // optional ADXL375 chip select on SPI (absent parts are detected at boot)
};

#if defined(__IMXRT1062__)
// Teensy 4.1: link 0 on Wire (18/19) and CS 10, 9; link 1 on Wire1 (17/16) and CS 8, 7.
const LinkWiring kWiring[app::kMaxLocalLinks] = {{&Wire, 0x28, 10, 9, 6}, {&Wire1, 0x28, 8, 7, 5}};
#else
// Feather M4 CAN: one I2C bus; the second BNO055 on its alternate address.
const LinkWiring kWiring[app::kMaxLocalLinks] = {{&Wire, 0x28, 5, 6, 11}, {&Wire, 0x29, 9, 10, 12}};
#endif

class MagChip {
 public:
  MagChip(std::int8_t cs) : cs_(cs), dev_(cs, kSpiHz, SPI_BITORDER_MSBFIRST, SPI_MODE0, &SPI) {}  // NOLINT

  bool begin() {
    ok_ = driver_.begin_SPI(std::uint8_t(cs_), &SPI, kSpiHz);
    if (!ok_) return false;
    driver_.setDataRate(LIS3MDL_DATARATE_1000_HZ);  // FAST_ODR, selects low-power mode
    driver_.setRange(LIS3MDL_RANGE_4_GAUSS);
    driver_.setOperationMode(LIS3MDL_CONTINUOUSMODE);
    dev_.begin();
    // Keep what the driver wrote (CTRL_REG1..5) to restore it after a brown-out of the chip.
    ok_ = readRegs(kMagCtrl1, ctrl_, sizeof ctrl_) && whoAmI();
    return ok_;
  }

  // One burst: STATUS, OUT_X..OUT_Z. Returns false when the chip does not answer.
  bool read(float out_uT[3], bool& fresh, bool& saturated, std::uint32_t& errors, std::uint32_t now_ms) {
    if (!ok_ || now_ms - last_check_ms_ >= kMagCheckMs) {
      if (!ok_ && now_ms - last_check_ms_ < kRetryMs) return false;
      last_check_ms_ = now_ms;
      const bool was_ok = ok_;
      ok_ = whoAmI();
      if (ok_ && !was_ok) ok_ = writeRegs(kMagCtrl1, ctrl_, sizeof ctrl_);  // re-configure after a fault
      if (!ok_) {
        ++errors;
        return false;
      }
    }
    std::uint8_t b[7];
    if (!readRegs(kMagStatus, b, sizeof b)) {
      ++errors;
      return false;
    }
    fresh = (b[0] & 0x08) != 0;  // ZYXDA
    saturated = false;
    for (int a = 0; a < 3; ++a) {
      const int raw = std::int16_t(std::uint16_t(b[1 + 2 * a]) | (std::uint16_t(b[2 + 2 * a]) << 8));
      saturated = saturated || nearFullScale(raw, kMagFullScale);
      out_uT[a] = float(raw) * (100.0f / 6842.0f);  // 1 gauss = 100 uT
    }
    return true;
  }

 private:
  bool whoAmI() {
    std::uint8_t id = 0;
    return readRegs(kMagWhoAmI, &id, 1) && id == kMagWhoAmIValue;
  }
  bool readRegs(std::uint8_t reg, std::uint8_t* buf, std::size_t n) {
    const std::uint8_t cmd = std::uint8_t(reg | kSpiRead | (n > 1 ? kSpiAutoIncrement : 0));
    return dev_.write_then_read(&cmd, 1, buf, n);
  }
  bool writeRegs(std::uint8_t reg, const std::uint8_t* buf, std::size_t n) {
    const std::uint8_t cmd = std::uint8_t(reg | (n > 1 ? kSpiAutoIncrement : 0));
    return dev_.write(buf, n, &cmd, 1);
  }

  std::int8_t cs_;
  Adafruit_LIS3MDL driver_;
  Adafruit_SPIDevice dev_;
  std::uint8_t ctrl_[5] = {};
  bool ok_ = false;
  std::uint32_t last_check_ms_ = 0;
};

// ADXL375 (+-200 g, datasheet rev. B): SPI mode 3, 5 MHz max; DEVID 0xE5; BW_RATE 0x0F =
// 3200 Hz output rate (1.6 kHz bandwidth); DATA_FORMAT bits 3:0 = 1011 as the part requires;
// 49 mg/LSB; data at 0x32..0x37. Optional per link: a part that is not there at boot is simply
// not reported (no kRawHighgPresent); one that stops answering is counted as an SPI error.
class HighgChip {
 public:
  explicit HighgChip(std::int8_t cs) : cs_(cs), dev_(cs, 5000000, SPI_BITORDER_MSBFIRST, SPI_MODE3, &SPI) {}

  bool begin() {
    if (cs_ < 0 || !dev_.begin()) return false;
    std::uint8_t id = 0;
    present_ = readRegs(0x00, &id, 1) && id == 0xE5 && write8(0x31, 0x0B) && write8(0x2C, 0x0F) && write8(0x2D, 0x08);
    return present_;
  }
  bool present() const { return present_; }

  // False when the part is absent or did not answer.
  bool read(float out_m_s2[3], bool& saturated, std::uint32_t& errors) {
    if (!present_) return false;
    std::uint8_t b[6];
    if (!readRegs(0x32, b, sizeof b)) {
      ++errors;
      return false;
    }
    saturated = false;
    for (int a = 0; a < 3; ++a) {
      const int raw = std::int16_t(std::uint16_t(b[2 * a]) | (std::uint16_t(b[2 * a + 1]) << 8));
      saturated = saturated || nearFullScale(raw, kHighgFullScale);
      out_m_s2[a] = float(raw) * (0.049f * 9.80665f);
    }
    return true;
  }

 private:
  static constexpr int kHighgFullScale = 4096;  // 200 g / 49 mg
  bool readRegs(std::uint8_t reg, std::uint8_t* buf, std::size_t n) {
    const std::uint8_t cmd = std::uint8_t(reg | 0x80 | (n > 1 ? 0x40 : 0));
    return dev_.write_then_read(&cmd, 1, buf, n);
  }
  bool write8(std::uint8_t reg, std::uint8_t v) { return dev_.write(&v, 1, &reg, 1); }

  std::int8_t cs_;
  Adafruit_SPIDevice dev_;
  bool present_ = false;
};

class ImuChip {
 public:
  ImuChip(TwoWire* wire, std::uint8_t address) : driver_(-1, address, wire), dev_(address, wire), wire_(wire) {}

  bool begin() {
    wire_->begin();
    wire_->setClock(kI2cHz);
    ok_ = driver_.begin(OPERATION_MODE_AMG) && configure();
    return ok_;
  }

  // One burst of 18 bytes: accelerometer, magnetometer, gyroscope (0x08..0x19).
  bool read(app::SensorReading& r, std::uint32_t& errors, std::uint32_t now_us, std::uint32_t now_ms) {
    if (!ok_) {
      if (now_ms - last_retry_ms_ < kRetryMs) return false;
      last_retry_ms_ = now_ms;
      ok_ = configure();  // blocks ~30 ms (mode switches); only while the chip is faulty
      if (!ok_) {
        ++errors;
        return false;
      }
    }
    std::uint8_t b[18];
    const std::uint8_t reg = kBnoAccelX;
    if (!dev_.write_then_read(&reg, 1, b, sizeof b)) {
      ++errors;
      if (++consecutive_errors_ >= 3) ok_ = false;  // then retried every kRetryMs
      return false;
    }
    consecutive_errors_ = 0;
    auto raw = [&](int i) { return int(std::int16_t(std::uint16_t(b[2 * i]) | (std::uint16_t(b[2 * i + 1]) << 8))); };
    bool accel_sat = false, gyro_sat = false;
    for (int a = 0; a < 3; ++a) {
      const int acc = raw(a), mag = raw(3 + a), gyr = raw(6 + a);
      accel_sat = accel_sat || nearFullScale(acc, kAccelFullScale);
      gyro_sat = gyro_sat || nearFullScale(gyr, kGyroFullScale);
      r.accel_m_s2[a] = float(acc) * 0.01f;
      r.mag_bno_uT[a] = float(mag) * (1.0f / 16.0f);
      r.gyro_rad_s[a] = float(gyr) * (1.0f / 16.0f) * 0.017453292519943295f;
    }
    if (accel_sat) r.flags |= proto::kRawAccelSaturated;
    if (gyro_sat) r.flags |= proto::kRawGyroSaturated;
    if (now_us - last_mag_us_ >= kBnoMagPeriodUs) last_mag_us_ = now_us;
    else r.flags |= proto::kRawMagBnoStale;
    return true;
  }

 private:
  bool write8(std::uint8_t reg, std::uint8_t value) {
    const std::uint8_t b[2] = {reg, value};
    return dev_.write(b, 2);
  }
  bool configure() {
    std::uint8_t id = 0;
    const std::uint8_t reg = kBnoChipId;
    if (!dev_.write_then_read(&reg, 1, &id, 1) || id != kBnoChipIdValue) return false;
    bool ok = write8(kBnoOprMode, kBnoModeConfig);
    delay(20);  // any mode -> CONFIG: 19 ms (datasheet table 3-6)
    ok = ok && write8(kBnoPage, 1) && write8(kBnoAccConfig, 0x1F) && write8(kBnoMagConfig, 0x1F) &&
         write8(kBnoGyrConfig0, 0x00) && write8(kBnoGyrConfig1, 0x00) && write8(kBnoPage, 0) &&
         write8(kBnoUnitSel, 0x00) && write8(kBnoOprMode, kBnoModeAmg);
    delay(8);  // CONFIG -> any mode: 7 ms
    consecutive_errors_ = 0;
    return ok;
  }

  Adafruit_BNO055 driver_;
  Adafruit_I2CDevice dev_;
  TwoWire* wire_;
  bool ok_ = false;
  int consecutive_errors_ = 0;
  std::uint32_t last_retry_ms_ = 0;
  std::uint32_t last_mag_us_ = 0;
};

class AdafruitSensors : public app::SensorPort {
 public:
  AdafruitSensors()
      : imu_{{kWiring[0].wire, kWiring[0].bno_address}, {kWiring[1].wire, kWiring[1].bno_address}},
        mag_{{kWiring[0].cs_a, kWiring[0].cs_b}, {kWiring[1].cs_a, kWiring[1].cs_b}},
        highg_{HighgChip(kWiring[0].cs_highg), HighgChip(kWiring[1].cs_highg)} {}

  void begin(int links) {
    SPI.begin();
    for (int l = 0; l < links && l < app::kMaxLocalLinks; ++l) {
      if (!imu_[l].begin()) ++i2c_errors_;
      for (auto& m : mag_[l])
        if (!m.begin()) ++spi_errors_;
      highg_[l].begin();  // optional: absent is not an error
    }
  }

  void read(int link, app::SensorReading& r) override {
    r = app::SensorReading{};
    if (link < 0 || link >= app::kMaxLocalLinks) {
      r.flags = proto::kRawFaultBno | proto::kRawFaultMagA | proto::kRawFaultMagB;
      return;
    }
    const std::uint32_t now_us = micros(), now_ms = millis();
    if (!imu_[link].read(r, i2c_errors_, now_us, now_ms))
      r.flags |= proto::kRawFaultBno | proto::kRawMagBnoStale | proto::kRawAccelSaturated | proto::kRawGyroSaturated;
    const std::uint16_t fault[2] = {proto::kRawFaultMagA, proto::kRawFaultMagB};
    const std::uint16_t stale[2] = {proto::kRawMagAStale, proto::kRawMagBStale};
    const std::uint16_t satur[2] = {proto::kRawMagASaturated, proto::kRawMagBSaturated};
    float* out[2] = {r.mag_a_uT, r.mag_b_uT};
    for (int k = 0; k < 2; ++k) {
      bool fresh = false, sat = false;
      if (!mag_[link][k].read(out[k], fresh, sat, spi_errors_, now_ms)) {
        r.flags |= fault[k] | stale[k];
        continue;
      }
      if (!fresh) r.flags |= stale[k];
      if (sat) r.flags |= satur[k];
    }
    bool hsat = false;
    if (highg_[link].read(r.highg_m_s2, hsat, spi_errors_)) {
      r.flags |= proto::kRawHighgPresent;
      if (hsat) r.flags |= proto::kRawHighgSaturated;
    }
  }
  std::uint32_t i2cErrors() const override { return i2c_errors_; }
  std::uint32_t spiErrors() const override { return spi_errors_; }

 private:
  ImuChip imu_[app::kMaxLocalLinks];
  MagChip mag_[app::kMaxLocalLinks][2];
  HighgChip highg_[app::kMaxLocalLinks];
  std::uint32_t i2c_errors_ = 0;
  std::uint32_t spi_errors_ = 0;
};

AdafruitSensors g_sensors;

}  // namespace

app::SensorPort& sensors() { return g_sensors; }

void beginSensors(int links) { g_sensors.begin(links); }

}  // namespace linkfuse::platform
