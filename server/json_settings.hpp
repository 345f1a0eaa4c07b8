#pragma once
// JSON <-> settings and commands: the one parser shared by experiment files, POST /api/commands
// and PATCH /api/config. Unknown keys, wrong types and out-of-range values are errors that
// name the field; nothing is changed unless the whole input is valid.

#include <nlohmann/json.hpp>

#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "core/commissioning.hpp"
#include "core/error.hpp"
#include "core/settings.hpp"
#include "drivers/sim/sim_motor.hpp"

namespace selftune {


/// What may change: the live loop refuses settings that need a restart.
enum class SettingsScope {
  experiment,  ///< everything, including sample_time and estimator.order
  live,        ///< a running loop: sample_time and estimator.order are refused
};

/// A parsed, validated command: new loop settings plus one-shot actions, and for the
/// simulator a new plant. `plant` is set only when the command had a "plant" key.
struct ParsedCommand {
  LoopCommand loop;
  std::optional<SimPlantSettings> plant;
};

/// Applies one command object (or an array of them, in order) to copies of the current
/// settings and validates the result. `plant` is null when the driver is not the simulator,
/// which makes a "plant" key an error. Throws InputError; `prefix` is prepended to fields.
ParsedCommand parse_command(const nlohmann::json& command, const LoopSettings& current, const SimPlantSettings* plant,
                            SettingsScope scope = SettingsScope::live, const std::string& prefix = "");

/// Applies a partial settings object (the sections of GET /api/config) and validates the result.
LoopSettings parse_settings_patch(const nlohmann::json& patch, const LoopSettings& current,
                                  SettingsScope scope, const std::string& prefix = "");

/// Applies a partial plant object ({"motor": {...}} or flat motor keys, noise_std, ...).
SimPlantSettings parse_plant_patch(const nlohmann::json& patch, const SimPlantSettings& current,
                                   const std::string& prefix = "plant.");

/// The options of a commissioning check, {"commission": {...}} (every key optional).
CommissioningConfig parse_commissioning(const nlohmann::json& j, const std::string& prefix = "commission.");
nlohmann::json to_json(const CommissioningResult& result);

/// Parses JSON text, refusing syntax errors, numbers out of range and nesting deeper than
/// check_depth allows without building the deep value. Throws InputError on `field`.
nlohmann::json parse_json_text(const std::string& text, const std::string& field = "");

/// Reads and parses a JSON file; a missing file or malformed JSON is an InputError on `field`.
nlohmann::json read_json_file(const std::string& path, const std::string& field);

nlohmann::json to_json(const LoopSettings& settings);
nlohmann::json to_json(const SimPlantSettings& plant);
nlohmann::json to_json(const MotorParams& motor);

namespace json_detail {
/// Helpers for the strict readers; exposed for the experiment parser.
double get_number(const nlohmann::json& value, const std::string& field);
int get_int(const nlohmann::json& value, const std::string& field);
bool get_bool(const nlohmann::json& value, const std::string& field);
std::string get_string(const nlohmann::json& value, const std::string& field);
void require_object(const nlohmann::json& value, const std::string& field);
[[noreturn]] void unknown_key(const std::string& field);
/// Refuses input nested deeper than `max_depth` before anything copies it: copying and dumping
/// nlohmann values recurse, and a 64 KiB body of '[' overflowed the stack (found by fuzzing).
/// Iterative. Throws InputError.
void check_depth(const nlohmann::json& value, std::size_t max_depth = 32);
/// Fails unless the simulator can discretize `plant` at Ts. Throws InputError.
void check_plant_at(const SimPlantSettings& plant, double Ts, const std::string& prefix);
/// With plant.sensor_dead_band > 0 the sensor is a one-turn potentiometer: it reads within
/// sensor_bias +- (pi - sensor_dead_band / 2) rad. A setpoint outside that is never reached (the
/// motor would turn on for ever): refused. Throws InputError naming `field`.
void check_setpoint_readable(double setpoint, const SimPlantSettings& plant, const std::string& field);
}  // namespace json_detail

}  // namespace selftune
