// Sensor arithmetic of the reference board, in integers (the firmware never formats floats).
// Plain C++, no Arduino headers: tested on the host (firmware/host/oio_host.cpp).
#pragma once

#include <stddef.h>
#include <stdint.h>

namespace oio {

// Sensirion CRC-8 (poly 0x31, init 0xFF) over one 16-bit word: sht3x_crc8({0xBE, 0xEF}) = 0x92.
uint8_t sht3x_crc8(const uint8_t* data, size_t n);

// SHT3x raw ticks -> centi-degC (T = -45 + 175 * S / 65535) and centi-%RH (RH = 100 * S / 65535),
// rounded to the nearest integer.
int32_t sht3x_centi_c(uint16_t raw);
int32_t sht3x_centi_rh(uint16_t raw);

// One SHT3x measurement frame (T msb, T lsb, crc, RH msb, RH lsb, crc): true and the two
// values when both CRCs match, false otherwise (the caller sends ERR instead of TH).
bool sht3x_decode(const uint8_t frame[6], int32_t* t_centi_c, int32_t* rh_centi_pct);

// ADC counts -> millivolts: round(counts * vref_mv / full_scale), full_scale = 2^bits - 1.
int32_t adc_to_mv(uint32_t counts, uint8_t bits, int32_t vref_mv);

// ADS1115 differential reading -> microvolts. fs_uv: the full scale of the chosen PGA gain
// (e.g. 2048000 for +-2.048 V); one count is fs_uv / 32768.
int32_t ads1115_to_uv(int16_t raw, int32_t fs_uv);

// Transimpedance amplifier: the working-electrode current [nA] from the output voltage
// relative to the virtual ground [uV] and the feedback resistor [ohm]: I = V / R_f, signed
// (oxidation current positive when the TIA output goes positive).
int32_t tia_current_na(int32_t v_uv, int32_t r_feedback_ohm);

}  // namespace oio
