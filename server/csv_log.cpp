#include "server/csv_log.hpp"

#include <charconv>
#include <cstring>
#include <stdexcept>

namespace selftune {

std::vector<std::string> csv_columns(int order) {
  std::vector<std::string> columns = {"t",     "r",     "y",     "u",     "prbs", "e",    "a1",   "a2",     "b1",
                                      "b2",    "beta0", "beta1", "beta2", "alpha", "mode", "ident", "p_trace"};
  if (order == 3) {
    for (const char* extra : {"a3", "b3", "beta3", "alpha2"}) columns.emplace_back(extra);
  }
  return columns;
}

namespace {

struct RowWriter {
  char* p;
  char* end;
  bool first = true;

  void separator() {
    if (!first && p < end) *p++ = ',';
    first = false;
  }
  void number(double v) {
    separator();
    const auto result = std::to_chars(p, end, v);  // shortest form that round-trips
    p = result.ec == std::errc() ? result.ptr : p;
  }
  void text(const char* s) {
    separator();
    const std::size_t n = std::min<std::size_t>(std::strlen(s), static_cast<std::size_t>(end - p));
    std::memcpy(p, s, n);
    p += n;
  }
  void integer(long v) {
    separator();
    const auto result = std::to_chars(p, end, v);
    p = result.ec == std::errc() ? result.ptr : p;
  }
};

}  // namespace

std::size_t format_csv_row(const Sample& s, char* out, std::size_t capacity) {
  RowWriter w{out, out + capacity};
  const int N = s.order;
  // t as n Ts rounded to the nanosecond, so 5.000000000000001 prints as 5.
  w.number(static_cast<double>(std::llround(s.t * 1e9)) / 1e9);
  w.number(s.r);
  w.number(s.y);
  w.number(s.u);
  w.number(s.prbs);
  w.number(s.e);
  w.number(s.theta[0]);
  w.number(s.theta[1]);
  w.number(s.theta[N]);
  w.number(s.theta[N + 1]);
  w.number(s.beta[0]);
  w.number(s.beta[1]);
  w.number(s.beta[2]);
  w.number(s.alpha[0]);
  w.text(s.held ? "fault" : to_string(s.active));
  w.integer(static_cast<long>(s.ident));
  w.number(s.p_trace);
  if (N == 3) {
    w.number(s.theta[2]);
    w.number(s.theta[5]);
    w.number(s.beta[3]);
    w.number(s.alpha[1]);
  }
  return static_cast<std::size_t>(w.p - out);
}

CsvLog::CsvLog(const std::string& path, int order, const std::vector<std::string>& comment_lines) {
  file_ = std::fopen(path.c_str(), "w");
  if (file_ == nullptr) throw std::runtime_error("cannot open " + path + " for writing: " + std::strerror(errno));
  for (const auto& line : comment_lines) std::fprintf(file_, "# %s\n", line.c_str());
  const auto columns = csv_columns(order);
  for (std::size_t i = 0; i < columns.size(); ++i) std::fprintf(file_, i ? ",%s" : "%s", columns[i].c_str());
  std::fputc('\n', file_);
}

CsvLog::~CsvLog() {
  if (file_ != nullptr) std::fclose(file_);
}

void CsvLog::write(const Sample& s) {
  char row[1024];
  const std::size_t n = format_csv_row(s, row, sizeof row - 1);
  row[n] = '\n';
  std::fwrite(row, 1, n + 1, file_);
  ++rows_;
}

void CsvLog::flush() { std::fflush(file_); }

}  // namespace selftune
