#pragma once
// `selftune serve`: the real-time loop, the HTTP API and the dashboard in one process.

#include <string>

#include "server/control_server.hpp"

namespace selftune {

struct ServeArgs {
  ServeOptions options;
  std::string config_path;  ///< optional JSON: loop settings, "plant", "comedi"
  bool period_given = false;
  static constexpr int kRtCpuAuto = -2;
  int rt_cpu = kRtCpuAuto;  ///< CPU for the loop thread; -1: not pinned
};

/// Runs until SIGINT or SIGTERM. Returns the exit status (0, or 2 for bad input or a device
/// that cannot be opened).
int serve_main(ServeArgs args);

}  // namespace selftune
