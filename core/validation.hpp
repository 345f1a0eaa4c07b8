#pragma once
// Validation results shared by every configuration struct.

#include <charconv>
#include <cmath>
#include <optional>
#include <string>

namespace selftune {

/// A rejected value: `field` is the dotted path of the offending setting
/// (for example "estimator.lambda"), `message` says what is wrong with it.
struct ValidationError {
  std::string field;
  std::string message;
};

namespace detail {

/// Shortest decimal form that round-trips, so the message shows the value as sent.
inline std::string format_value(double v) {
  char buffer[32];
  const auto result = std::to_chars(buffer, buffer + sizeof buffer, v);
  return std::string(buffer, result.ptr);
}

/// A limit for a message: as it is when short (0.0005, 1e6), else to 6 significant digits
/// and said to be rounded ("about 62.8319" for pi / 0.05).
inline std::string format_limit(double v) {
  std::string exact = format_value(v);
  if (exact.size() <= 9) return exact;
  char buffer[32];
  const auto result = std::to_chars(buffer, buffer + sizeof buffer, v, std::chars_format::general, 6);
  return "about " + std::string(buffer, result.ptr);
}

/// Fails unless lo < v < hi (open bounds) or lo <= v <= hi (closed), and v is finite.
inline std::optional<ValidationError> check_range(const std::string& field, double v, double lo,
                                                  double hi, bool lo_closed, bool hi_closed) {
  const bool ok = std::isfinite(v) && (lo_closed ? v >= lo : v > lo) && (hi_closed ? v <= hi : v < hi);
  if (ok) return std::nullopt;
  std::string range = std::string(lo_closed ? "[" : "(") + format_limit(lo) + ", " +
                      format_limit(hi) + (hi_closed ? "]" : ")");
  return ValidationError{field, field + " " + format_value(v) + " must be in " + range};
}

inline std::optional<ValidationError> check_positive(const std::string& field, double v) {
  if (std::isfinite(v) && v > 0) return std::nullopt;
  return ValidationError{field, field + " " + format_value(v) + " must be finite and > 0"};
}

inline std::optional<ValidationError> check_finite(const std::string& field, double v) {
  if (std::isfinite(v)) return std::nullopt;
  return ValidationError{field, field + " " + format_value(v) + " must be finite"};
}

}  // namespace detail
}  // namespace selftune
