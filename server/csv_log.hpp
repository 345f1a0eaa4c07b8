#pragma once
// The CSV log of ARCHITECTURE.md: a comment block with the settings and version, then
// t,r,y,u,prbs,e,a1,a2,b1,b2,beta0,beta1,beta2,alpha,mode,ident,p_trace
// (order 3 appends a3,b3,beta3,alpha2 so the first 17 columns keep their meaning).

#include <cstdint>
#include <string>
#include <vector>

#include "core/sample.hpp"

namespace selftune {

/// The column names for a model of `order`.
std::vector<std::string> csv_columns(int order);

/// Formats one sample as a CSV row (no newline) into `out`; returns the length. Allocation-free.
std::size_t format_csv_row(const Sample& s, char* out, std::size_t capacity);

/// Complete data rows of a log file (lines after the header that end in a newline): what a
/// reader of the file gets, whatever cut the writing short. -1 if it cannot be read.
std::int64_t count_csv_rows(const std::string& path);

/// Writes a log file. Not real-time safe (file I/O). Every write is checked: a failed flush
/// cuts the file back to its last complete row, so the file never ends mid-row, and the log
/// refuses further rows; the error is the errno of the failing call.
class CsvLog {
 public:
  enum class Open {
    create_new,  ///< a run's log: never overwrites a file (O_EXCL)
    replace,     ///< `selftune run --csv FILE`: truncates
  };
  /// Opens `path`, writes the comment block and the header and flushes them. Throws
  /// StorageError ("cannot create run-3-step.csv: Permission denied").
  CsvLog(const std::string& path, int order, const std::vector<std::string>& comment_lines, Open open);
  ~CsvLog();
  CsvLog(const CsvLog&) = delete;
  CsvLog& operator=(const CsvLog&) = delete;

  /// Buffers one row (written by flush(), or when the buffer is large).
  void write(const Sample& s);
  /// Writes the buffered rows to the kernel. 0, or the errno of the first failure so far.
  int flush();
  /// flush(), fsync and close. 0 or the first errno. Safe to call twice.
  int close();

  [[nodiscard]] std::int64_t rows_on_disk() const { return rows_on_disk_; }
  [[nodiscard]] int error() const { return error_; }
  /// The operation and reason of the first failure, "log write: No space left on device".
  [[nodiscard]] std::string error_text() const;

 private:
  int write_all(const char* data, std::size_t size);

  int fd_ = -1;
  std::string path_;
  std::string buffer_;
  std::int64_t rows_buffered_ = 0;
  std::int64_t rows_on_disk_ = 0;
  std::int64_t bytes_on_disk_ = 0;  ///< end of the last complete row
  int error_ = 0;
  const char* error_op_ = "";
};

}  // namespace selftune
