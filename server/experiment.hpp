#pragma once
// Experiment files (ARCHITECTURE.md "Experiment files"): initial settings for the loop and the
// plant (the simulator's settings, or an external child process), a duration and a schedule
// of commands.

#include <nlohmann/json.hpp>

#include <optional>
#include <string>
#include <vector>

#include "core/settings.hpp"
#include "drivers/external/external_driver.hpp"
#include "drivers/sim/sim_motor.hpp"
#include "server/json_settings.hpp"

namespace selftune {

struct ExperimentEvent {
  double t = 0.0;  ///< s; applied before the first sample at or after t
  ParsedCommand command;
  nlohmann::json source;  ///< the event as written, without "t"
  /// {"clear_fault": true}: the run leaves a safety fault here, as after that command to the
  /// server (an experiment has no STOP latch: the loop goes on in the mode it is in).
  bool clear_fault = false;
};

struct Experiment {
  std::string name;
  std::string description;
  double duration = 40.0;  ///< s; samples n = 0 .. round(duration / Ts)
  LoopSettings settings;   ///< before the first event
  SimPlantSettings plant;  ///< the simulator's; unused when `external` is set
  /// "plant": {"external": {...}}: a child process is the plant (no plant commands then).
  std::optional<ExternalPlantConfig> external;
  std::vector<ExperimentEvent> events;  ///< sorted by t, each validated against the state before it
};

/// Parses and validates a whole experiment. Throws InputError naming the field.
Experiment parse_experiment(const nlohmann::json& document);

/// Reads FILE and parses it; a missing file or malformed JSON is an InputError too.
Experiment load_experiment(const std::string& path);

}  // namespace selftune
