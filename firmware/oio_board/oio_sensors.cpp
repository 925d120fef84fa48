#include "oio_sensors.h"

namespace oio {

uint8_t sht3x_crc8(const uint8_t* data, size_t n) {
  uint8_t crc = 0xFF;
  for (size_t i = 0; i < n; ++i) {
    crc ^= data[i];
    for (int b = 0; b < 8; ++b) {
      crc = (crc & 0x80) ? static_cast<uint8_t>((crc << 1) ^ 0x31) : static_cast<uint8_t>(crc << 1);
    }
  }
  return crc;
}

namespace {

// round(num / den) for den > 0, num of either sign
int64_t div_round(int64_t num, int64_t den) {
  return num >= 0 ? (num + den / 2) / den : -((-num + den / 2) / den);
}

}  // namespace

int32_t sht3x_centi_c(uint16_t raw) {
  return static_cast<int32_t>(div_round(17500LL * raw, 65535) - 4500);
}

int32_t sht3x_centi_rh(uint16_t raw) {
  return static_cast<int32_t>(div_round(10000LL * raw, 65535));
}

bool sht3x_decode(const uint8_t frame[6], int32_t* t_centi_c, int32_t* rh_centi_pct) {
  if (sht3x_crc8(frame, 2) != frame[2] || sht3x_crc8(frame + 3, 2) != frame[5]) return false;
  *t_centi_c = sht3x_centi_c(static_cast<uint16_t>((frame[0] << 8) | frame[1]));
  *rh_centi_pct = sht3x_centi_rh(static_cast<uint16_t>((frame[3] << 8) | frame[4]));
  return true;
}

int32_t adc_to_mv(uint32_t counts, uint8_t bits, int32_t vref_mv) {
  int64_t full = (1LL << bits) - 1;
  return static_cast<int32_t>(div_round(static_cast<int64_t>(counts) * vref_mv, full));
}

int32_t ads1115_to_uv(int16_t raw, int32_t fs_uv) {
  return static_cast<int32_t>(div_round(static_cast<int64_t>(raw) * fs_uv, 32768));
}

int32_t tia_current_na(int32_t v_uv, int32_t r_feedback_ohm) {
  // I [nA] = V [uV] * 1000 / R [ohm]
  return static_cast<int32_t>(div_round(static_cast<int64_t>(v_uv) * 1000, r_feedback_ohm));
}

}  // namespace oio
