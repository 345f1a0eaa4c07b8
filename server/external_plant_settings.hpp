#pragma once
// The "plant" section that names an external plant, {"external": {"command": [...], "timeout": S}},
// in experiment files and in `selftune serve --config` (docs/external-plant.md). Apart from
// driver_factory so that the experiment parser does not pull in comedilib.

#include <nlohmann/json.hpp>

#include <string>

#include "drivers/external/external_driver.hpp"

namespace selftune {

/// True when a "plant" section names an external plant: {"external": {...}}.
bool names_external_plant(const nlohmann::json& plant);

/// Reads a "plant" section {"external": {"command": [...], "timeout": S}}; an external plant
/// is its own model, so no simulator key may stand beside "external". Throws InputError.
ExternalPlantConfig parse_external_plant(const nlohmann::json& plant, const std::string& prefix = "plant.");

/// {"external": {"command": [...], "timeout": S}}, as parse_external_plant reads it.
nlohmann::json to_json(const ExternalPlantConfig& config);

}  // namespace selftune
