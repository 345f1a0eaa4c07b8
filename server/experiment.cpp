#include "server/experiment.hpp"

#include <algorithm>
#include <cmath>

#include "drivers/sim/sim_motor.hpp"
#include "server/external_plant_settings.hpp"

namespace selftune {

using nlohmann::json;
using namespace json_detail;

namespace {

/// The simulator's substeps over a whole run: a sample may take up to 100 000 of them, and a
/// million-second run at that rate would take hours of CPU.
constexpr double kMaxRunSubsteps = 1e9;  // about a minute at 50 ns a substep

void check_substep_cost(const SimPlantSettings& plant, double Ts, double seconds, const std::string& prefix) {
  if (!plant.substepped()) return;
  const double total = static_cast<double>(SimMotor::substeps_for(plant, Ts)) * std::ceil(seconds / Ts);
  if (total <= kMaxRunSubsteps) return;
  throw InputError(prefix + "substep", prefix + "substep " + detail::format_value(plant.substep) + " s over " +
                                           detail::format_value(seconds) + " s at sample_time " + detail::format_value(Ts) +
                                           " s is " + detail::format_value(total) + " simulator substeps, more than " +
                                           detail::format_value(kMaxRunSubsteps) +
                                           " (about a minute of CPU): make substep larger or the run shorter");
}

}  // namespace

Experiment parse_experiment(const json& document) {
  check_depth(document);
  if (!document.is_object()) {
    throw InputError("", "an experiment must be a JSON object of settings, not " + std::string(document.type_name()));
  }
  Experiment ex;
  json settings_part = json::object();
  const json* events = nullptr;
  for (const auto& [key, value] : document.items()) {
    if (key == "name") {
      ex.name = get_string(value, key);
    } else if (key == "description") {
      ex.description = get_string(value, key);
    } else if (key == "duration") {
      ex.duration = get_number(value, key);
    } else if (key == "plant") {
      if (names_external_plant(value)) {
        ex.external = parse_external_plant(value, "plant.");
      } else {
        ex.plant = parse_plant_patch(value, ex.plant, "plant.");
      }
    } else if (key == "events") {
      if (!value.is_array()) throw InputError("events", "events must be an array");
      events = &value;
    } else {
      settings_part[key] = value;  // the loop settings, checked below
    }
  }
  ex.settings = parse_settings_patch(settings_part, LoopSettings{}, SettingsScope::experiment);
  const double Ts = ex.settings.sample_time;
  check_plant_at(ex.plant, Ts, "plant.");
  if (!(ex.duration >= Ts && ex.duration <= 1e6)) {
    throw InputError("duration", "duration " + detail::format_value(ex.duration) + " must be in [sample_time, 1e6] s");
  }
  if (ex.duration / Ts > 5e9) throw InputError("duration", "duration / sample_time must be at most 5e9 samples");
  if (!ex.external) {
    check_setpoint_readable(ex.settings.setpoint, ex.plant, "setpoint");
    check_substep_cost(ex.plant, Ts, ex.duration, "plant.");
  }

  if (events != nullptr) {
    std::vector<std::pair<double, std::size_t>> order;
    for (std::size_t i = 0; i < events->size(); ++i) {
      const std::string field = "events[" + std::to_string(i) + "]";
      const json& event = (*events)[i];
      require_object(event, field);
      if (!event.contains("t")) throw InputError(field + ".t", field + ".t is missing");
      const double t = get_number(event["t"], field + ".t");
      if (t < 0.0 || t > ex.duration) {
        throw InputError(field + ".t", field + ".t " + detail::format_value(t) + " must be in [0, duration]");
      }
      order.emplace_back(t, i);
    }
    std::stable_sort(order.begin(), order.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
    // Each event is validated against the settings it will meet when the run reaches it.
    LoopSettings running = ex.settings;
    SimPlantSettings plant = ex.plant;
    for (const auto& [t, i] : order) {
      const std::string field = "events[" + std::to_string(i) + "]";
      json body = (*events)[i];
      body.erase("t");
      ExperimentEvent event;
      event.t = t;
      event.source = body;
      if (ex.external && body.contains("plant")) {
        throw InputError(field + ".plant", field + ".plant: plant commands change the simulator, and this "
                                           "experiment's plant is external (plant.external)");
      }
      // The server's action, not a setting: taken out before the command parser sees the rest,
      // as server/settings_store.cpp does.
      const bool has_clear_fault = body.contains("clear_fault");
      if (has_clear_fault) {
        event.clear_fault = get_bool(body["clear_fault"], field + ".clear_fault");
        body.erase("clear_fault");
      }
      const SimPlantSettings* simulator = ex.external ? nullptr : &plant;
      event.command = has_clear_fault && body.empty()
                          ? ParsedCommand{LoopCommand{running, false}, std::nullopt}
                          : parse_command(body, running, simulator, SettingsScope::live, field + ".");
      running = event.command.loop.settings;
      if (event.command.plant) {
        plant = *event.command.plant;
        check_substep_cost(plant, Ts, ex.duration - t, field + ".plant.");
      }
      ex.events.push_back(std::move(event));
    }
  }
  return ex;
}

Experiment load_experiment(const std::string& path) { return parse_experiment(read_json_file(path, "file")); }

LiveExperiment plan_live_experiment(const json& document, double period_s, bool simulator, const std::string& prefix) {
  check_depth(document);
  require_object(document, prefix.empty() ? "" : prefix.substr(0, prefix.size() - 1));
  auto refuse_plant = [&](const json& plant, const std::string& field) {
    if (names_external_plant(plant)) {
      throw InputError(field, field + ".external: an uploaded experiment cannot start a program on the server");
    }
    if (!simulator) {
      throw InputError(field, field + ": this server drives hardware, and the file's plant settings are the "
                                      "simulator's: leave them out to run it on the rig");
    }
  };
  LiveExperiment live;
  live.duration = NAN;
  json settings = json::object();
  const json* events = nullptr;
  for (const auto& [key, value] : document.items()) {
    const std::string field = prefix + key;
    if (key == "name") {
      live.name = get_string(value, field);
    } else if (key == "description") {
      get_string(value, field);
    } else if (key == "duration") {
      live.duration = get_number(value, field);
    } else if (key == "sample_time") {
      const double Ts = get_number(value, field);
      if (std::abs(Ts - period_s) > 1e-9 * period_s) {
        throw InputError(field, field + " " + detail::format_value(Ts) + " s is not this server's period, " +
                                    detail::format_value(period_s) + " s (serve --period): leave it out or restart the server");
      }
    } else if (key == "events") {
      if (!value.is_array()) throw InputError(field, field + " must be an array");
      if (value.size() > LiveExperiment::kMaxEvents) {
        throw InputError(field, field + ": " + std::to_string(value.size()) + " events, more than " +
                                    std::to_string(LiveExperiment::kMaxEvents));
      }
      events = &value;
    } else {
      if (key == "plant") refuse_plant(value, field);
      settings[key] = value;
    }
  }
  if (std::isnan(live.duration)) throw InputError(prefix + "duration", prefix + "duration is missing, s");
  if (!(live.duration >= period_s && live.duration <= 3600)) {
    throw InputError(prefix + "duration", prefix + "duration " + detail::format_value(live.duration) +
                                              " must be in [the period, 3600] s for a recorded run");
  }
  if (!settings.empty()) {
    live.start.push_back(settings);
    live.start_fields.push_back(prefix);
  }
  if (events == nullptr) return live;

  for (std::size_t i = 0; i < events->size(); ++i) {
    const std::string field = prefix + "events[" + std::to_string(i) + "]";
    const json& event = (*events)[i];
    require_object(event, field);
    if (!event.contains("t")) throw InputError(field + ".t", field + ".t is missing");
    const double t = get_number(event["t"], field + ".t");
    if (t < 0.0 || t > live.duration) {
      throw InputError(field + ".t", field + ".t " + detail::format_value(t) + " must be in [0, duration]");
    }
    json command = event;
    command.erase("t");
    if (command.contains("clear_fault")) {
      throw InputError(field + ".clear_fault", field + ".clear_fault: a live experiment ends at a fault, "
                                                       "and only a person clears one");
    }
    if (command.contains("plant")) refuse_plant(command["plant"], field + ".plant");
    // As `selftune run` applies events: before the first sample at or after t.
    const auto offset = static_cast<std::int64_t>(std::ceil(t / period_s - 1e-9));
    live.events.push_back({offset, t, i, std::move(command)});
  }
  std::stable_sort(live.events.begin(), live.events.end(), [](const auto& a, const auto& b) { return a.t < b.t; });
  // Events of the first sample go with the settings, in the run's start command.
  auto first_later = live.events.begin();
  while (first_later != live.events.end() && first_later->offset == 0) {
    live.start.push_back(first_later->command);
    live.first_sample_events.push_back(*first_later);
    live.start_fields.push_back(prefix + "events[" + std::to_string(first_later->index) + "].");
    ++first_later;
  }
  live.events.erase(live.events.begin(), first_later);
  return live;
}

}  // namespace selftune
