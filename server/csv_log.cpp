#include "server/csv_log.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <cstring>
#include <filesystem>

#include "core/error.hpp"

namespace selftune {

std::vector<std::string> csv_columns(int order) {
  std::vector<std::string> columns = {"t",     "r",     "y",     "u",     "prbs", "e",    "a1",   "a2",     "b1",
                                      "b2",    "beta0", "beta1", "beta2", "alpha", "mode", "ident", "p_trace"};
  if (order == 3) {
    for (const char* extra : {"a3", "b3", "beta3", "alpha2"}) columns.emplace_back(extra);
  }
  // The estimates' deviations last, so every older column keeps its place.
  for (const char part : {'a', 'b'}) {
    for (int k = 1; k <= order; ++k) {
      std::string name(1, part);  // not a + on a temporary: GCC 12 warns falsely (PR 105329)
      name += std::to_string(k);
      name += "_std";
      columns.push_back(std::move(name));
    }
  }
  // What the actuator applied (the regressor's input; u is what the loop wrote), the
  // supervisor's verdict on the design and why it fell back to the PD (docs/algorithms.md section 8).
  for (const char* extra : {"u_applied", "design", "fallback", "robustness"}) columns.emplace_back(extra);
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
  w.text(s.commissioning ? "commission" : s.held ? "fault" : to_string(s.active));
  w.integer(static_cast<long>(s.ident));
  w.number(s.p_trace);
  if (N == 3) {
    w.number(s.theta[2]);
    w.number(s.theta[5]);
    w.number(s.beta[3]);
    w.number(s.alpha[1]);
  }
  for (int k = 0; k < 2 * N; ++k) w.number(s.theta_std[k]);
  w.number(s.u_applied);
  w.text(to_string(s.design));
  w.text(to_string(s.fallback));
  w.number(s.robustness);
  return static_cast<std::size_t>(w.p - out);
}

std::int64_t count_csv_rows(const std::string& path) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return -1;
  std::int64_t lines = 0;       // complete lines that are not comments
  bool line_start = true, comment = false;
  char buffer[1 << 16];
  for (;;) {
    const ssize_t n = ::read(fd, buffer, sizeof buffer);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) break;
    for (ssize_t i = 0; i < n; ++i) {
      if (line_start) comment = buffer[i] == '#';
      line_start = buffer[i] == '\n';
      if (line_start && !comment) ++lines;
    }
  }
  ::close(fd);
  return std::max<std::int64_t>(0, lines - 1);  // the header line
}

CsvLog::CsvLog(const std::string& path, int order, const std::vector<std::string>& comment_lines, Open open)
    : path_(path) {
  const int flags = O_WRONLY | O_CREAT | O_CLOEXEC | (open == Open::create_new ? O_EXCL : O_TRUNC);
  fd_ = ::open(path.c_str(), flags, 0644);
  const std::string name = std::filesystem::path(path).filename().string();
  if (fd_ < 0) throw StorageError("cannot create " + name + ": " + std::strerror(errno));
  for (const auto& line : comment_lines) buffer_ += "# " + line + "\n";
  const auto columns = csv_columns(order);
  for (std::size_t i = 0; i < columns.size(); ++i) buffer_ += (i ? "," : "") + columns[i];
  buffer_ += '\n';
  if (const int error = flush(); error != 0) {
    ::close(fd_);
    fd_ = -1;
    if (open == Open::create_new) ::unlink(path.c_str());
    throw StorageError("cannot write " + name + ": " + std::strerror(error));
  }
  buffer_.reserve(1 << 16);
}

CsvLog::~CsvLog() { close(); }

void CsvLog::write(const Sample& s) {
  if (error_ != 0 || fd_ < 0) return;
  char row[1024];
  const std::size_t n = format_csv_row(s, row, sizeof row - 1);
  row[n] = '\n';
  buffer_.append(row, n + 1);
  ++rows_buffered_;
  if (buffer_.size() >= (1u << 18)) flush();  // a batch run writes millions of rows
}

int CsvLog::write_all(const char* data, std::size_t size) {
  while (size > 0) {
    const ssize_t n = ::write(fd_, data, size);
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) return errno;
    if (n == 0) return EIO;
    data += n;
    size -= static_cast<std::size_t>(n);
  }
  return 0;
}

int CsvLog::flush() {
  if (error_ != 0 || fd_ < 0 || buffer_.empty()) return error_;
  if (const int error = write_all(buffer_.data(), buffer_.size()); error != 0) {
    error_ = error;
    error_op_ = "log write";
    // A partial write leaves half a row: cut back to the last complete one. Should even that
    // fail, readers still stop at the last newline (count_csv_rows).
    const int truncated = ::ftruncate(fd_, bytes_on_disk_);
    static_cast<void>(truncated);
  } else {
    bytes_on_disk_ += static_cast<std::int64_t>(buffer_.size());
    rows_on_disk_ += rows_buffered_;
    // Writes into a file someone deleted succeed and are lost: say so instead.
    struct stat st {};
    if (::fstat(fd_, &st) == 0 && st.st_nlink == 0) {
      error_ = ENOENT;
      error_op_ = "log file deleted";
    }
  }
  buffer_.clear();
  rows_buffered_ = 0;
  return error_;
}

int CsvLog::close() {
  if (fd_ < 0) return error_;
  flush();
  if (error_ == 0 && ::fsync(fd_) != 0 && errno != EINVAL) {
    error_ = errno;
    error_op_ = "log sync";
  }
  if (::close(fd_) != 0 && error_ == 0 && errno != EINTR) {
    error_ = errno;
    error_op_ = "log close";
  }
  fd_ = -1;
  return error_;
}

std::string CsvLog::error_text() const {
  if (error_ == 0) return "";
  return std::string(error_op_) + ": " + std::strerror(error_);
}

}  // namespace selftune
