#include "server/driver_factory.hpp"

#include <map>

// comedilib.h defines unprefixed macros (AREF_*, CR_PACK, ...): keep it in this one file.
#include "drivers/comedi/comedi_driver.hpp"
#include "drivers/sim/sim_driver.hpp"
#include "server/external_plant_settings.hpp"
#include "server/json_settings.hpp"

namespace selftune {

using nlohmann::json;
using namespace json_detail;

namespace {

void read_channel(const json& j, ComediChannelConfig& channel, const std::string& prefix) {
  require_object(j, prefix.substr(0, prefix.size() - 1));
  for (const auto& [key, value] : j.items()) {
    const std::string field = prefix + key;
    if (key == "subdevice") channel.subdevice = get_int(value, field);
    else if (key == "channel") channel.channel = get_int(value, field);
    else if (key == "range") channel.range = get_int(value, field);
    else if (key == "aref") {
      const std::string text = get_string(value, field);
      const auto aref = comedi_aref_from_string(text);
      if (!aref) throw InputError(field, field + " \"" + text + "\" must be ground, common or diff");
      channel.aref = *aref;
    } else {
      unknown_key(field);
    }
  }
}

ComediConfig parse_comedi(const json& j) {
  ComediConfig c;
  require_object(j, "comedi");
  for (const auto& [key, value] : j.items()) {
    const std::string field = "comedi." + key;
    if (key == "device") c.device = get_string(value, field);
    else if (key == "ai") read_channel(value, c.ai, field + ".");
    else if (key == "ao") read_channel(value, c.ao, field + ".");
    else if (key == "sensor_gain") c.sensor_gain = get_number(value, field);
    else if (key == "sensor_offset") c.sensor_offset = get_number(value, field);
    else if (key == "actuator_gain") c.actuator_gain = get_number(value, field);
    else if (key == "output_limit") c.output_limit = get_number(value, field);
    else if (key == "calibration_file") c.calibration_file = get_string(value, field);
    else if (key == "calibration") {
      const std::string text = get_string(value, field);
      const auto calibration = comedi_calibration_from_string(text);
      if (!calibration) throw InputError(field, field + " \"" + text + "\" must be auto, soft or none");
      c.calibration = *calibration;
    } else {
      unknown_key(field);
    }
  }
  if (auto error = c.validate("comedi.")) throw InputError(error->field, error->message);
  return c;
}

}  // namespace

std::unique_ptr<Driver> make_driver(const std::string& name, const json& section,
                                    const std::optional<SimPlantSettings>& plant, double period_s) {
  if (name == "sim") {
    if (!section.empty()) unknown_key("sim." + section.begin().key());
    return std::make_unique<SimDriver>(*plant, period_s);
  }
  if (name == "comedi") return std::make_unique<ComediDriver>(parse_comedi(section));
  if (name == "external") {
    return std::make_unique<ExternalDriver>(parse_external_plant(section), period_s, ExternalTiming::realtime);
  }
  throw InputError("--driver", "--driver \"" + name + "\" must be sim, comedi or external");
}

}  // namespace selftune
