// Host build of the board's protocol and sensor code, driven by a script on stdin, for tests.
// Every line the board would send goes to stdout, byte for byte. Script lines:
//
//   T <t_us>                          set the board clock (uint32 microseconds)
//   SEQ <n>                           set the next sequence number
//   IN <text>                         the host sends <text>\r\n (a command line)
//   MOX <idx> <vc_mv> <vrl_mv>...     a MOX record (sent only while streaming)
//   ADC <idx> <bits> <vref_mv> <vc_counts> <counts>...   MOX from raw ADC counts
//   EC <idx> <step> <t_since_us> <nA> an EC record
//   ADS <idx> <step> <t_since_us> <raw> <fs_uv> <r_ohm>  EC from an ADS1115 reading
//   TH <idx> <centi_C> <centi_pct>    a TH record (only when changed)
//   SHT <idx> <b0> .. <b5>            TH from an SHT3x frame (hex bytes); ERR 2 on bad CRC
//   ERR <code> <text>                 an ERR record
//
// Build: g++ -std=c++17 -I../oio_board oio_host.cpp ../oio_board/oio_protocol.cpp
//        ../oio_board/oio_sensors.cpp -o oio_host
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include "oio_protocol.h"
#include "oio_sensors.h"

namespace {

void emit(const char* buf, size_t n) {
  if (n) std::fwrite(buf, 1, n, stdout);
}

std::vector<long long> numbers(std::istringstream& in) {
  std::vector<long long> v;
  long long x;
  while (in >> x) v.push_back(x);
  return v;
}

}  // namespace

int main() {
  oio::Board board("0.1.0", "host");
  uint32_t t_us = 0;
  char out[oio::kMaxLine];
  std::string line;
  while (std::getline(std::cin, line)) {
    std::istringstream in(line);
    std::string op;
    in >> op;
    if (op == "T") {
      unsigned long long t;
      in >> t;
      t_us = static_cast<uint32_t>(t);
    } else if (op == "SEQ") {
      unsigned long long n;
      in >> n;
      board.encoder().set_seq(static_cast<uint32_t>(n));
    } else if (op == "IN") {
      std::string text = line.size() > 3 ? line.substr(3) : std::string();
      text += "\r\n";
      for (char c : text) emit(out, board.on_byte(c, t_us, out));
    } else if (op == "MOX" || op == "ADC") {
      std::vector<long long> v = numbers(in);
      std::vector<int32_t> vrl;
      int32_t vc;
      if (op == "MOX") {
        vc = static_cast<int32_t>(v.at(1));
        for (size_t i = 2; i < v.size(); ++i) vrl.push_back(static_cast<int32_t>(v[i]));
      } else {  // idx bits vref_mv vc_counts counts...
        uint8_t bits = static_cast<uint8_t>(v.at(1));
        int32_t vref = static_cast<int32_t>(v.at(2));
        vc = oio::adc_to_mv(static_cast<uint32_t>(v.at(3)), bits, vref);
        for (size_t i = 4; i < v.size(); ++i) {
          vrl.push_back(oio::adc_to_mv(static_cast<uint32_t>(v[i]), bits, vref));
        }
      }
      emit(out, board.mox(out, t_us, static_cast<uint8_t>(v.at(0)), vc, vrl.data(), vrl.size()));
    } else if (op == "EC") {
      std::vector<long long> v = numbers(in);
      emit(out, board.ec(out, t_us, static_cast<uint8_t>(v.at(0)), static_cast<int32_t>(v.at(1)),
                         static_cast<uint32_t>(v.at(2)), static_cast<int32_t>(v.at(3))));
    } else if (op == "ADS") {  // idx step t_since raw fs_uv r_ohm
      std::vector<long long> v = numbers(in);
      int32_t uv = oio::ads1115_to_uv(static_cast<int16_t>(v.at(3)), static_cast<int32_t>(v.at(4)));
      int32_t na = oio::tia_current_na(uv, static_cast<int32_t>(v.at(5)));
      emit(out, board.ec(out, t_us, static_cast<uint8_t>(v.at(0)), static_cast<int32_t>(v.at(1)),
                         static_cast<uint32_t>(v.at(2)), na));
    } else if (op == "TH") {
      std::vector<long long> v = numbers(in);
      emit(out, board.th(out, t_us, static_cast<uint8_t>(v.at(0)), static_cast<int32_t>(v.at(1)),
                         static_cast<int32_t>(v.at(2))));
    } else if (op == "SHT") {
      int idx;
      in >> idx;
      uint8_t frame[6];
      for (uint8_t& b : frame) {
        unsigned x;
        in >> std::hex >> x;
        b = static_cast<uint8_t>(x);
      }
      int32_t t_c, rh;
      if (oio::sht3x_decode(frame, &t_c, &rh)) {
        emit(out, board.th(out, t_us, static_cast<uint8_t>(idx), t_c, rh));
      } else {
        emit(out, board.err(out, t_us, 2, "SHT_CRC"));
      }
    } else if (op == "ERR") {
      long long code;
      in >> code;
      std::string text;
      std::getline(in >> std::ws, text);
      emit(out, board.err(out, t_us, static_cast<int32_t>(code), text.c_str()));
    } else if (!op.empty()) {
      std::fprintf(stderr, "oio_host: unknown script line: %s\n", line.c_str());
      return 2;
    }
  }
  std::fflush(stdout);
  return 0;
}
