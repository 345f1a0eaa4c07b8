#include "server/external_plant_settings.hpp"

#include "server/json_settings.hpp"

namespace selftune {

using nlohmann::json;
using namespace json_detail;

bool names_external_plant(const json& plant) { return plant.is_object() && plant.contains("external"); }

ExternalPlantConfig parse_external_plant(const json& plant, const std::string& prefix) {
  require_object(plant, prefix.substr(0, prefix.size() - 1));
  for (const auto& [key, value] : plant.items()) {
    if (key == "external") continue;
    const std::string field = prefix + key;
    throw InputError(field, field + ": an external plant is its own model, so " + prefix +
                                "external takes no simulator settings beside it");
  }
  const std::string section = prefix + "external";
  if (!plant.contains("external")) throw InputError(section, section + " is missing");
  const json& j = plant["external"];
  require_object(j, section);
  ExternalPlantConfig c;
  bool has_command = false;
  for (const auto& [key, value] : j.items()) {
    const std::string field = section + "." + key;
    if (key == "command") {
      if (!value.is_array()) throw InputError(field, field + " must be an array of strings: the program and its arguments");
      for (std::size_t i = 0; i < value.size(); ++i) {
        c.command.push_back(get_string(value[i], field + "[" + std::to_string(i) + "]"));
      }
      has_command = true;
    } else if (key == "timeout") {
      c.timeout_s = get_number(value, field);
    } else {
      unknown_key(field);
    }
  }
  if (!has_command) throw InputError(section + ".command", section + ".command is missing: the program to run, as an array");
  if (auto error = c.validate(section + ".")) throw InputError(error->field, error->message);
  return c;
}

json to_json(const ExternalPlantConfig& config) {
  return {{"external", {{"command", config.command}, {"timeout", config.timeout_s}}}};
}

}  // namespace selftune
