// The $OIO line protocol of the fingertip sensor board (docs/sensor-board-protocol.md),
// board side. Plain C++ (no Arduino headers, no heap, no printf), so the same code runs in
// the sketch and in the host test program (firmware/host/oio_host.cpp).
//
//   $OIO,<TYPE>,<seq>,<t_mcu_us>,<field>,...*<CRC16 as 4 upper-case hex>\r\n
//
// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over the bytes between '$' and '*'.
// seq: uint32, +1 per line sent (every type), wraps at 2^32. t_mcu_us: the caller's
// free-running microsecond clock (micros() on Arduino), uint32, wraps every 71.6 min.
#pragma once

#include <stddef.h>
#include <stdint.h>

namespace oio {

constexpr uint8_t kProtocolVersion = 1;
constexpr size_t kMaxLine = 256;     // the host drops longer lines
constexpr size_t kMaxCommand = 64;   // longest command line the board accepts
constexpr int32_t kErrBadCommand = 1;

// CRC-16/CCITT-FALSE of data[0..n). Check value: crc16("123456789", 9) == 0x29B1.
uint16_t crc16(const char* data, size_t n);

enum class Command : uint8_t { kNone, kStart, kStop, kHello, kBad };

// Parses one framed command line ("$OIO,START*05D3", CR/LF already stripped or not).
Command parse_command(const char* line, size_t n);

// Formats records into a caller buffer of at least kMaxLine bytes; each call returns the line
// length (CRLF included, no terminating NUL counted) and advances seq by one. A record that
// would not fit returns 0 and leaves seq unchanged.
class Encoder {
 public:
  Encoder(const char* firmware, const char* board_id);

  size_t hello(char* out, uint32_t t_us);
  size_t mox(char* out, uint32_t t_us, uint8_t idx, int32_t vc_mv, const int32_t* vrl_mv,
             size_t n_channels);
  size_t ec(char* out, uint32_t t_us, uint8_t idx, int32_t step_id, uint32_t t_since_step_us,
            int32_t current_na);
  size_t th(char* out, uint32_t t_us, uint8_t idx, int32_t t_centi_c, int32_t rh_centi_pct);
  size_t err(char* out, uint32_t t_us, int32_t code, const char* text);

  uint32_t seq() const { return seq_; }
  void set_seq(uint32_t seq) { seq_ = seq; }

 private:
  class Line;
  size_t finish(Line& line);

  const char* firmware_;
  const char* board_id_;
  uint32_t seq_ = 0;
};

// The board's session: START / STOP / HELLO handling and the rule that nothing is streamed
// before START (the host's port open flushes its input; earlier lines would be lost).
class Board {
 public:
  Board(const char* firmware, const char* board_id) : enc_(firmware, board_id) {}

  // Feed one received byte. When it completes a command line, the reply (an H line for START
  // and HELLO, ERR 1 BAD_COMMAND for anything malformed) is written to out and its length
  // returned; otherwise 0. out must hold kMaxLine bytes.
  size_t on_byte(char c, uint32_t t_us, char* out);

  bool streaming() const { return streaming_; }

  // Data records: written only while streaming (else 0 and seq unchanged).
  size_t mox(char* out, uint32_t t_us, uint8_t idx, int32_t vc_mv, const int32_t* vrl_mv,
             size_t n_channels);
  size_t ec(char* out, uint32_t t_us, uint8_t idx, int32_t step_id, uint32_t t_since_step_us,
            int32_t current_na);
  // TH only when the value changed since the last TH of this idx, or after START (0 otherwise).
  size_t th(char* out, uint32_t t_us, uint8_t idx, int32_t t_centi_c, int32_t rh_centi_pct);
  // Board-side problems are reported even when not streaming (the host logs them).
  size_t err(char* out, uint32_t t_us, int32_t code, const char* text) {
    return enc_.err(out, t_us, code, text);
  }

  Encoder& encoder() { return enc_; }

 private:
  static constexpr uint8_t kMaxTh = 8;
  Encoder enc_;
  bool streaming_ = false;
  char cmd_[kMaxCommand];
  size_t cmd_len_ = 0;
  bool cmd_overflow_ = false;
  bool th_valid_[kMaxTh] = {};
  int32_t th_last_[kMaxTh][2] = {};
};

}  // namespace oio
