#pragma once
// Builds the driver `selftune serve` was asked for from its JSON section of --config.

#include <nlohmann/json.hpp>

#include <memory>
#include <optional>
#include <string>

#include "drivers/driver.hpp"
#include "drivers/sim/sim_motor.hpp"

namespace selftune {

/// "sim" (the plant settings are required), "comedi" or "external" (`section` is then the
/// config's "plant" section, {"external": {...}}). Throws InputError for bad settings.
std::unique_ptr<Driver> make_driver(const std::string& name, const nlohmann::json& section,
                                    const std::optional<SimPlantSettings>& plant, double period_s);

}  // namespace selftune
