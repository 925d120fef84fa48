// Reference firmware of the oio fingertip sensor board, for a Raspberry Pi Pico (RP2040) with
// the Arduino-Pico core (earlephilhower/arduino-pico). It speaks docs/sensor-board-protocol.md:
// nothing is sent before the host's START; then MOX at 100 Hz, EC at 100 Hz during a
// chronoamperometric potential step sequence, TH at 1 Hz (only on change).
//
// Hardware (firmware/README.md has the wiring table and the bill of materials):
//   MOX: sensor and load resistor R_L as a divider on 3V3; V_RL on GP26 (ADC0), the divider
//        supply V_c through a 1:2 divider on GP27 (ADC1).
//   EC:  three-electrode cell on a potentiostat front end (control amplifier + transimpedance
//        amplifier, R_f = 1 Mohm); the bias comes from a PWM + RC filter on GP15; the ADS1115
//        (I2C 0x48) reads the TIA output against the virtual ground, AIN0 - AIN1, +-2.048 V.
//   T/RH: SHT31 (I2C 0x44), high repeatability single shot.
//   I2C on GP4 (SDA) / GP5 (SCL) at 400 kHz.
//
// All protocol code (framing, CRC, sequence and clock fields, START/STOP) is in
// oio_protocol.cpp and the sensor arithmetic in oio_sensors.cpp: plain C++ tested on the host.
#include <Arduino.h>
#include <Wire.h>

#include "oio_protocol.h"
#include "oio_sensors.h"

namespace {

constexpr char kFirmware[] = "0.1.0";
constexpr char kBoardId[] = "pico1";

constexpr uint8_t kPinVrl = 26;      // ADC0
constexpr uint8_t kPinVc = 27;       // ADC1, through a 1:2 divider
constexpr uint8_t kPinBiasPwm = 15;  // EC bias: PWM into a 10 k / 10 uF RC filter
constexpr int32_t kVrefMv = 3300;
constexpr uint8_t kAdcBits = 12;

constexpr uint8_t kAdsAddr = 0x48;
constexpr uint8_t kShtAddr = 0x44;
constexpr int32_t kAdsFsUv = 2048000;   // PGA +-2.048 V
constexpr int32_t kTiaOhm = 1000000;    // TIA feedback resistor

constexpr uint8_t kMoxIdx = 0;  // sensor indices on the fingertip (ArmModel sensor frames)
constexpr uint8_t kEcIdx = 1;

constexpr uint32_t kMoxPeriodUs = 10000;   // 100 Hz
constexpr uint32_t kEcPeriodUs = 10000;    // 100 Hz
constexpr uint32_t kThPeriodUs = 1000000;  // 1 Hz
constexpr uint32_t kStepPeriodUs = 5000000;  // a new potential step every 5 s
const uint16_t kBiasLevels[] = {2048, 2600};  // PWM levels (12-bit) of the two potentials

oio::Board board(kFirmware, kBoardId);
char line[oio::kMaxLine];

uint32_t t_mox = 0, t_ec = 0, t_th = 0, t_step = 0;
int32_t step_id = -1;
bool ads_ok = false;

void send(size_t n) {
  if (n) Serial.write(reinterpret_cast<const uint8_t*>(line), n);
}

// --- ADS1115, register level (no library) --------------------------------------------------------

bool ads_write_config() {
  // OS=1 (start), MUX=000 (AIN0-AIN1), PGA=010 (+-2.048 V), MODE=0 (continuous),
  // DR=111 (860 SPS), comparator off (0x3)
  const uint16_t config = 0x8000 | (0x0 << 12) | (0x2 << 9) | (0x0 << 8) | (0x7 << 5) | 0x3;
  Wire.beginTransmission(kAdsAddr);
  Wire.write(0x01);
  Wire.write(static_cast<uint8_t>(config >> 8));
  Wire.write(static_cast<uint8_t>(config & 0xFF));
  return Wire.endTransmission() == 0;
}

bool ads_read(int16_t* raw) {
  Wire.beginTransmission(kAdsAddr);
  Wire.write(0x00);  // conversion register
  if (Wire.endTransmission(false) != 0) return false;
  if (Wire.requestFrom(kAdsAddr, static_cast<uint8_t>(2)) != 2) return false;
  uint16_t hi = Wire.read(), lo = Wire.read();
  *raw = static_cast<int16_t>((hi << 8) | lo);
  return true;
}

// --- SHT31 -----------------------------------------------------------------------------------------

bool sht_read(int32_t* t_centi_c, int32_t* rh_centi_pct, bool* crc_ok) {
  Wire.beginTransmission(kShtAddr);
  Wire.write(0x24);  // single shot, high repeatability, no clock stretching
  Wire.write(0x00);
  if (Wire.endTransmission() != 0) return false;
  delay(16);  // max measurement time 15.5 ms (blocks this loop once a second)
  if (Wire.requestFrom(kShtAddr, static_cast<uint8_t>(6)) != 6) return false;
  uint8_t frame[6];
  for (uint8_t& b : frame) b = Wire.read();
  *crc_ok = oio::sht3x_decode(frame, t_centi_c, rh_centi_pct);
  return true;
}

// --- tasks -----------------------------------------------------------------------------------------

void poll_host() {
  while (Serial.available() > 0) {
    char c = static_cast<char>(Serial.read());
    bool was_streaming = board.streaming();
    send(board.on_byte(c, micros(), line));
    if (board.streaming() && !was_streaming) {
      uint32_t now = micros();
      t_mox = t_ec = now;
      t_th = now - kThPeriodUs;  // a TH line right after the hello
      t_step = now - kStepPeriodUs;
    }
  }
}

void task_mox(uint32_t now) {
  if (now - t_mox < kMoxPeriodUs) return;
  t_mox += kMoxPeriodUs;
  int32_t vrl = oio::adc_to_mv(analogRead(kPinVrl), kAdcBits, kVrefMv);
  int32_t vc = 2 * oio::adc_to_mv(analogRead(kPinVc), kAdcBits, kVrefMv);
  send(board.mox(line, micros(), kMoxIdx, vc, &vrl, 1));
}

void task_ec(uint32_t now) {
  if (now - t_step >= kStepPeriodUs) {
    t_step = now;
    step_id += 1;
    analogWrite(kPinBiasPwm, kBiasLevels[step_id % 2]);
  }
  if (now - t_ec < kEcPeriodUs) return;
  t_ec += kEcPeriodUs;
  int16_t raw;
  uint32_t t = micros();
  if (!ads_ok || !ads_read(&raw)) {
    send(board.err(line, t, 3, "ADS1115_READ"));
    ads_ok = ads_write_config();
    return;
  }
  int32_t na = oio::tia_current_na(oio::ads1115_to_uv(raw, kAdsFsUv), kTiaOhm);
  send(board.ec(line, t, kEcIdx, step_id, t - t_step, na));
}

void task_th(uint32_t now) {
  if (now - t_th < kThPeriodUs) return;
  t_th += kThPeriodUs;
  int32_t t_c, rh;
  bool crc_ok = false;
  uint32_t t = micros();
  if (!sht_read(&t_c, &rh, &crc_ok)) {
    send(board.err(line, t, 4, "SHT31_I2C"));
  } else if (!crc_ok) {
    send(board.err(line, t, 2, "SHT_CRC"));
  } else {
    // the same T/RH sits beside both sensors on the fingertip
    send(board.th(line, t, kMoxIdx, t_c, rh));
    send(board.th(line, t, kEcIdx, t_c, rh));
  }
}

}  // namespace

void setup() {
  Serial.begin(115200);  // USB CDC: the baud rate is ignored
  analogReadResolution(kAdcBits);
  analogWriteResolution(12);
  analogWriteFreq(20000);
  Wire.setSDA(4);
  Wire.setSCL(5);
  Wire.begin();
  Wire.setClock(400000);
  ads_ok = ads_write_config();
  analogWrite(kPinBiasPwm, kBiasLevels[0]);
  // silent until START (docs/sensor-board-protocol.md): the host's port open flushes input
}

void loop() {
  poll_host();
  if (!board.streaming()) return;
  uint32_t now = micros();
  task_mox(now);
  task_ec(now);
  task_th(now);
}
