#pragma once
// The CSV log of ARCHITECTURE.md: a comment block with the settings and version, then
// t,r,y,u,prbs,e,a1,a2,b1,b2,beta0,beta1,beta2,alpha,mode,ident,p_trace
// (order 3 appends a3,b3,beta3,alpha2 so the first 17 columns keep their meaning).

#include <cstdio>
#include <string>
#include <vector>

#include "core/sample.hpp"

namespace selftune {

/// The column names for a model of `order`.
std::vector<std::string> csv_columns(int order);

/// Formats one sample as a CSV row (no newline) into `out`; returns the length. Allocation-free.
std::size_t format_csv_row(const Sample& s, char* out, std::size_t capacity);

/// Writes a log file. Not real-time safe (file I/O).
class CsvLog {
 public:
  /// Opens `path` for writing; throws std::runtime_error if it cannot.
  CsvLog(const std::string& path, int order, const std::vector<std::string>& comment_lines);
  ~CsvLog();
  CsvLog(const CsvLog&) = delete;
  CsvLog& operator=(const CsvLog&) = delete;

  void write(const Sample& s);
  /// Pushes buffered rows to the kernel.
  void flush();
  [[nodiscard]] std::size_t rows() const { return rows_; }

 private:
  std::FILE* file_ = nullptr;
  std::size_t rows_ = 0;
};

}  // namespace selftune
