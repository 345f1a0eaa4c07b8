#pragma once
// Wall-clock time stamps for what the server writes down (runs, STOPs, commissioning).

#include <ctime>
#include <string>

namespace selftune {

/// Now, UTC, ISO 8601 to the second ("2026-12-15T01:40:51Z").
inline std::string iso_now() {
  const std::time_t now = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&now, &tm);
  char buffer[32];
  std::strftime(buffer, sizeof buffer, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buffer;
}

}  // namespace selftune
