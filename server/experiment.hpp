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

/// An experiment file as a recorded run of the live loop (POST /api/runs, kind "experiment"):
/// its settings become the run's first command and each event a command at its sample, just
/// what a user could send by hand. So the running server's rules (the rig's limits, the
/// commissioning check, a latched STOP) apply to them as to any command, and the settings the
/// file leaves out stay as they are (in `selftune run` they are the defaults).
struct LiveExperiment {
  struct Event {
    std::int64_t offset = 0;  ///< samples after the run's first: the first at or after t
    double t = 0.0;
    std::size_t index = 0;    ///< in the file's events, for error messages
    nlohmann::json command;   ///< the event without "t"
  };
  /// A request body holds at most 64 KiB: about 2700 of the shortest events.
  static constexpr std::size_t kMaxEvents = 2000;
  std::string name;
  double duration = 0.0;
  nlohmann::json start = nlohmann::json::array();  ///< commands applied at the run's first sample
  std::vector<std::string> start_fields;           ///< the field prefix of each, as in the file
  std::vector<Event> events;                       ///< the later ones, in time order
  std::vector<Event> first_sample_events;          ///< those sent with the settings (in `start`)
};

/// Checks the file's structure for a live run at the server's `period_s` (sample_time, if
/// given, must be it; a duration of at most an hour; at most kMaxEvents; no external plant; a simulator plant or
/// plant event only when `simulator`; no clear_fault: a fault ends a live experiment). The
/// commands themselves are validated by the caller against the live settings. Field names
/// start with `prefix`. Throws InputError.
LiveExperiment plan_live_experiment(const nlohmann::json& document, double period_s, bool simulator,
                                    const std::string& prefix);

}  // namespace selftune
