// libFuzzer target: experiment files, as `selftune run` reads them. Bytes -> JSON ->
// parse_experiment; InputError is the only exception it may throw. An accepted experiment must
// be what the file said (fuzz_checks.hpp's model applied to the top-level settings, the plant
// and each event in time order), valid and finite throughout, and run headless
// (run_experiment, the same loop on virtual time) with every sample's voltage finite and within
// the limit and a finite summary that dumps as JSON.

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <optional>

#include "fuzz/fuzz_checks.hpp"
#include "fuzz/json_mutator.hpp"
#include "server/experiment.hpp"
#include "server/runner.hpp"

using namespace selftune;
using namespace selftune::fuzz;

namespace {

/// Longer experiments are parsed and checked but not run, to keep the fuzzer fast;
/// SELFTUNE_FUZZ_MAX_SAMPLES overrides it.
std::int64_t max_samples() {
  static const std::int64_t value = [] {
    const char* env = std::getenv("SELFTUNE_FUZZ_MAX_SAMPLES");
    return env != nullptr ? std::atoll(env) : std::int64_t{20000};
  }();
  return value;
}

void check_model(const json& document, const Experiment& ex) {
  const LoopSettings defaults{};
  const SimPlantSettings plant_defaults{};
  json settings_part = json::object();
  for (const auto& [key, value] : document.items()) {
    if (key != "name" && key != "description" && key != "duration" && key != "plant" && key != "events") {
      settings_part[key] = value;
    }
  }
  const json expected = expected_settings(settings_part, to_json(defaults));
  SELFTUNE_FUZZ_CHECK("model", same(expected, to_json(ex.settings)),
                      "experiment settings differ from the file:\n     expected " + show(expected) + "\n     actual   " +
                          show(to_json(ex.settings)));
  const json plant_expected = document.contains("plant") ? expected_plant(document["plant"], to_json(plant_defaults))
                                                         : to_json(plant_defaults);
  SELFTUNE_FUZZ_CHECK("model", same(plant_expected, to_json(ex.plant)),
                      "experiment plant differs from the file:\n     expected " + show(plant_expected) +
                          "\n     actual   " + show(to_json(ex.plant)));
  SELFTUNE_FUZZ_CHECK("model", ex.name == document.value("name", std::string()), "name differs");
  SELFTUNE_FUZZ_CHECK("model", ex.description == document.value("description", std::string()), "description differs");
  SELFTUNE_FUZZ_CHECK("model", ex.duration == document.value("duration", 40.0), "duration differs");

  const std::size_t given = document.contains("events") ? document["events"].size() : 0;
  SELFTUNE_FUZZ_CHECK("model", ex.events.size() == given,
                      std::to_string(ex.events.size()) + " events parsed of " + std::to_string(given));
  json running = to_json(ex.settings);
  json plant = to_json(ex.plant);
  double t_before = 0.0;
  for (std::size_t i = 0; i < ex.events.size(); ++i) {
    const ExperimentEvent& event = ex.events[i];
    SELFTUNE_FUZZ_CHECK("events", event.t >= t_before && event.t >= 0.0 && event.t <= ex.duration,
                        "event " + std::to_string(i) + " at t " + std::to_string(event.t) + " out of order or range");
    t_before = event.t;
    SELFTUNE_FUZZ_CHECK("events", !event.source.contains("t"), "event source keeps its t");
    const LoopSettings& s = event.command.loop.settings;
    check_accepted_settings(s, "experiment event");
    SELFTUNE_FUZZ_CHECK("events", s.sample_time == ex.settings.sample_time && s.estimator.order == ex.settings.estimator.order,
                        "an event changes sample_time or estimator.order: " + show(event.source));
    // clear_fault is the experiment's own key (the server's action); the rest is a command.
    json command_part = event.source;
    const bool clear_fault = command_part.contains("clear_fault") && command_part["clear_fault"] == true;
    command_part.erase("clear_fault");
    SELFTUNE_FUZZ_CHECK("model", event.clear_fault == clear_fault, "clear_fault differs: " + show(event.source));
    const ExpectedCommand expected_event = expected_command(command_part, running, plant);
    SELFTUNE_FUZZ_CHECK("model", same(expected_event.settings, to_json(s)),
                        "event settings differ from the event merged onto the settings before it:\n     event    " +
                            show(event.source) + "\n     expected " + show(expected_event.settings) + "\n     actual   " +
                            show(to_json(s)));
    SELFTUNE_FUZZ_CHECK("model", expected_event.reset_estimator == event.command.loop.reset_estimator,
                        "reset_estimator differs: " + show(event.source));
    SELFTUNE_FUZZ_CHECK("model", expected_event.plant.is_null() != event.command.plant.has_value(),
                        "a plant change without a plant key or the other way round: " + show(event.source));
    if (event.command.plant) {
      check_accepted_plant(*event.command.plant, "experiment event plant");
      SELFTUNE_FUZZ_CHECK("model", same(expected_event.plant, to_json(*event.command.plant)),
                          "event plant differs from the event merged onto the plant before it: " + show(event.source));
      plant = to_json(*event.command.plant);
    }
    running = to_json(s);
  }
}

void check_run(const Experiment& ex) {
  double limit = ex.settings.voltage_limit;  // the largest limit in force at any time
  for (const auto& event : ex.events) limit = std::max(limit, event.command.loop.settings.voltage_limit);
  std::int64_t count = 0;
  const RunSummary summary = run_experiment(ex, [&](const Sample& s) {
    SELFTUNE_FUZZ_CHECK("sim_finite", std::isfinite(s.y),
                        "simulator angle not finite at n " + std::to_string(s.n) + " for the accepted plant");
    check_sample(s, limit, "run_experiment");
    ++count;
  });
  const auto expected_samples = std::llround(ex.duration / ex.settings.sample_time) + 1;
  SELFTUNE_FUZZ_CHECK("summary", summary.samples == expected_samples && count == expected_samples,
                      std::to_string(summary.samples) + " samples in the summary, " + std::to_string(count) +
                          " seen, expected " + std::to_string(expected_samples));
  SELFTUNE_FUZZ_CHECK("summary", std::isfinite(summary.max_abs_u) && summary.max_abs_u <= limit,
                      "max_abs_u " + std::to_string(summary.max_abs_u));
  bool finite = std::isfinite(summary.final_p_trace) && std::isfinite(summary.max_p_trace) &&
                std::isfinite(summary.max_abs_estimate);
  for (double v : summary.final_estimates) finite = finite && std::isfinite(v);
  SELFTUNE_FUZZ_CHECK("summary", finite, "non-finite estimate or P trace in the summary");
  bool truth_finite = true;
  for (double v : summary.true_parameters) truth_finite = truth_finite && std::isfinite(v);
  SELFTUNE_FUZZ_CHECK("sim_finite", truth_finite, "the exact ZOH model of the accepted plant is not finite");
  const json j = to_json(summary);
  (void)j.dump();  // what `selftune run` prints; throws on invalid UTF-8, which would be a bug here
}

}  // namespace

SELFTUNE_FUZZ_JSON_MUTATOR

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  json document;
  if (!parse_bytes(data, size, document)) return 0;
  std::optional<Experiment> ex;
  try {
    ex = parse_experiment(document);
  } catch (const InputError&) {
    return 0;
  }
  if (ex->external) {
    // An external plant is a program to run: its settings are checked here, it is never started.
    SELFTUNE_FUZZ_CHECK("model", !ex->external->validate().has_value(), "an accepted plant.external does not validate");
    for (const auto& event : ex->events) {
      SELFTUNE_FUZZ_CHECK("events", !event.command.plant, "a plant command accepted for an external plant");
    }
    return 0;
  }
  check_accepted_settings(ex->settings, "experiment settings");
  check_accepted_plant(ex->plant, "experiment plant");
  check_model(document, *ex);
  try {
    const Experiment again = parse_experiment(as_signed(document));
    SELFTUNE_FUZZ_CHECK("int_repr", same(to_json(again.settings), to_json(ex->settings)) &&
                                        same(to_json(again.plant), to_json(ex->plant)) &&
                                        again.events.size() == ex->events.size(),
                        "parse_experiment reads signed integers differently");
  } catch (const InputError& e) {
    SELFTUNE_FUZZ_CHECK("int_repr", false,
                        "parse_experiment refuses the file with signed integers: " + std::string(e.what()));
  }
  if (std::llround(ex->duration / ex->settings.sample_time) + 1 <= max_samples()) check_run(*ex);
  return 0;
}
