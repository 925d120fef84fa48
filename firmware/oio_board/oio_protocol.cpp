#include "oio_protocol.h"

namespace oio {

uint16_t crc16(const char* data, size_t n) {
  uint16_t crc = 0xFFFF;
  for (size_t i = 0; i < n; ++i) {
    crc ^= static_cast<uint16_t>(static_cast<uint8_t>(data[i])) << 8;
    for (int b = 0; b < 8; ++b) {
      crc = (crc & 0x8000) ? static_cast<uint16_t>((crc << 1) ^ 0x1021)
                           : static_cast<uint16_t>(crc << 1);
    }
  }
  return crc;
}

namespace {

bool equal(const char* a, size_t n, const char* word) {
  size_t i = 0;
  for (; i < n && word[i] != '\0'; ++i) {
    if (a[i] != word[i]) return false;
  }
  return i == n && word[i] == '\0';
}

int hex_digit(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  return -1;
}

const char kHex[] = "0123456789ABCDEF";

}  // namespace

Command parse_command(const char* line, size_t n) {
  while (n > 0 && (line[n - 1] == '\r' || line[n - 1] == '\n')) --n;
  // "$" body "*" XXXX
  if (n < 6 || line[0] != '$' || line[n - 5] != '*') return Command::kBad;
  uint16_t want = 0;
  for (size_t i = n - 4; i < n; ++i) {
    int d = hex_digit(line[i]);
    if (d < 0) return Command::kBad;
    want = static_cast<uint16_t>((want << 4) | d);
  }
  const char* body = line + 1;
  size_t body_len = n - 6;
  if (crc16(body, body_len) != want) return Command::kBad;
  if (body_len < 4 || !equal(body, 4, "OIO,")) return Command::kBad;
  const char* word = body + 4;
  size_t word_len = body_len - 4;
  if (equal(word, word_len, "START")) return Command::kStart;
  if (equal(word, word_len, "STOP")) return Command::kStop;
  if (equal(word, word_len, "HELLO")) return Command::kHello;
  return Command::kBad;
}

// A bounded line builder: every append checks the space left, so nothing overruns out.
class Encoder::Line {
 public:
  explicit Line(char* out) : out_(out) { put('$'); }

  void put(char c) {
    if (len_ + 1 < kMaxLine) {
      out_[len_++] = c;
    } else {
      full_ = true;
    }
  }
  void raw(const char* s) {
    for (; *s; ++s) put(*s);
  }
  void text(const char* s) {
    for (; *s; ++s) {
      // the protocol forbids these in text fields; replace them so the line stays parseable
      unsigned char c = static_cast<unsigned char>(*s);
      bool bad = c == ',' || c == '*' || c == '$' || c < 0x20 || c > 0x7E;
      put(bad ? '_' : static_cast<char>(c));
    }
  }
  void u32(uint32_t v) {
    char digits[10];
    int n = 0;
    do {
      digits[n++] = static_cast<char>('0' + v % 10);
      v /= 10;
    } while (v != 0);
    while (n > 0) put(digits[--n]);
  }
  void i32(int32_t v) {
    if (v < 0) {
      put('-');
      // magnitude as uint32: also right for INT32_MIN
      u32(static_cast<uint32_t>(-(static_cast<int64_t>(v))));
    } else {
      u32(static_cast<uint32_t>(v));
    }
  }
  void field_u32(uint32_t v) { put(','); u32(v); }
  void field_i32(int32_t v) { put(','); i32(v); }
  void field_text(const char* s) { put(','); text(s); }

  char* out() { return out_; }
  size_t len() const { return len_; }
  bool full() const { return full_; }

 private:
  char* out_;
  size_t len_ = 0;
  bool full_ = false;
};

Encoder::Encoder(const char* firmware, const char* board_id)
    : firmware_(firmware), board_id_(board_id) {}

size_t Encoder::finish(Line& line) {
  uint16_t crc = crc16(line.out() + 1, line.len() - 1);
  line.put('*');
  for (int shift = 12; shift >= 0; shift -= 4) line.put(kHex[(crc >> shift) & 0xF]);
  line.put('\r');
  line.put('\n');
  if (line.full()) return 0;
  seq_ += 1;  // uint32 arithmetic: wraps to 0 after 4294967295
  return line.len();
}

size_t Encoder::hello(char* out, uint32_t t_us) {
  Line line(out);
  line.raw("OIO,H");
  line.field_u32(seq_);
  line.field_u32(t_us);
  line.field_u32(kProtocolVersion);
  line.field_text(firmware_);
  line.field_text(board_id_);
  return finish(line);
}

size_t Encoder::mox(char* out, uint32_t t_us, uint8_t idx, int32_t vc_mv, const int32_t* vrl_mv,
                    size_t n_channels) {
  if (n_channels == 0) return 0;  // a MOX record needs at least one V_RL channel
  Line line(out);
  line.raw("OIO,MOX");
  line.field_u32(seq_);
  line.field_u32(t_us);
  line.field_u32(idx);
  line.field_i32(vc_mv);
  for (size_t i = 0; i < n_channels; ++i) line.field_i32(vrl_mv[i]);
  return finish(line);
}

size_t Encoder::ec(char* out, uint32_t t_us, uint8_t idx, int32_t step_id,
                   uint32_t t_since_step_us, int32_t current_na) {
  Line line(out);
  line.raw("OIO,EC");
  line.field_u32(seq_);
  line.field_u32(t_us);
  line.field_u32(idx);
  line.field_i32(step_id);
  line.field_u32(t_since_step_us);
  line.field_i32(current_na);
  return finish(line);
}

size_t Encoder::th(char* out, uint32_t t_us, uint8_t idx, int32_t t_centi_c,
                   int32_t rh_centi_pct) {
  Line line(out);
  line.raw("OIO,TH");
  line.field_u32(seq_);
  line.field_u32(t_us);
  line.field_u32(idx);
  line.field_i32(t_centi_c);
  line.field_i32(rh_centi_pct);
  return finish(line);
}

size_t Encoder::err(char* out, uint32_t t_us, int32_t code, const char* text) {
  Line line(out);
  line.raw("OIO,ERR");
  line.field_u32(seq_);
  line.field_u32(t_us);
  line.field_i32(code);
  line.field_text(text);
  return finish(line);
}

size_t Board::on_byte(char c, uint32_t t_us, char* out) {
  if (c != '\n') {
    if (cmd_len_ < kMaxCommand) {
      cmd_[cmd_len_++] = c;
    } else {
      cmd_overflow_ = true;
    }
    return 0;
  }
  size_t n = cmd_len_;
  bool overflow = cmd_overflow_;
  cmd_len_ = 0;
  cmd_overflow_ = false;
  if (n == 0 || (n == 1 && cmd_[0] == '\r')) return 0;  // empty line: ignored
  Command cmd = overflow ? Command::kBad : parse_command(cmd_, n);
  switch (cmd) {
    case Command::kStart:
      streaming_ = true;
      for (uint8_t i = 0; i < kMaxTh; ++i) th_valid_[i] = false;  // TH again after START
      return enc_.hello(out, t_us);
    case Command::kHello:
      return enc_.hello(out, t_us);
    case Command::kStop:
      streaming_ = false;
      return 0;
    default:
      return enc_.err(out, t_us, kErrBadCommand, "BAD_COMMAND");
  }
}

size_t Board::mox(char* out, uint32_t t_us, uint8_t idx, int32_t vc_mv, const int32_t* vrl_mv,
                  size_t n_channels) {
  return streaming_ ? enc_.mox(out, t_us, idx, vc_mv, vrl_mv, n_channels) : 0;
}

size_t Board::ec(char* out, uint32_t t_us, uint8_t idx, int32_t step_id,
                 uint32_t t_since_step_us, int32_t current_na) {
  return streaming_ ? enc_.ec(out, t_us, idx, step_id, t_since_step_us, current_na) : 0;
}

size_t Board::th(char* out, uint32_t t_us, uint8_t idx, int32_t t_centi_c, int32_t rh_centi_pct) {
  if (!streaming_) return 0;
  if (idx < kMaxTh) {
    if (th_valid_[idx] && th_last_[idx][0] == t_centi_c && th_last_[idx][1] == rh_centi_pct) {
      return 0;
    }
    size_t n = enc_.th(out, t_us, idx, t_centi_c, rh_centi_pct);
    if (n) {
      th_valid_[idx] = true;
      th_last_[idx][0] = t_centi_c;
      th_last_[idx][1] = rh_centi_pct;
    }
    return n;
  }
  return enc_.th(out, t_us, idx, t_centi_c, rh_centi_pct);
}

}  // namespace oio
