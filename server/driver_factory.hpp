#pragma once
// Builds the driver `selftune serve` was asked for from its JSON section of --config.

#include <nlohmann/json.hpp>

#include <memory>
#include <optional>
#include <string>

#include "drivers/driver.hpp"
#include "drivers/external/external_driver.hpp"
#include "drivers/sim/sim_motor.hpp"

namespace selftune {

/// "sim" (the plant settings are required), "comedi" or "external" (`section` is then the
/// config's "plant" section, {"external": {...}}). Throws InputError for bad settings.
std::unique_ptr<Driver> make_driver(const std::string& name, const nlohmann::json& section,
                                    const std::optional<SimPlantSettings>& plant, double period_s);

/// True when a "plant" section names an external plant: {"external": {...}}.
bool names_external_plant(const nlohmann::json& plant);

/// Reads a "plant" section {"external": {"command": [...], "timeout": S}}; an external plant
/// is its own model, so no simulator key may stand beside "external". Throws InputError.
ExternalPlantConfig parse_external_plant(const nlohmann::json& plant, const std::string& prefix = "plant.");

/// {"external": {"command": [...], "timeout": S}}, as parse_external_plant reads it.
nlohmann::json to_json(const ExternalPlantConfig& config);

}  // namespace selftune
