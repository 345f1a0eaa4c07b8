// libFuzzer target: the command and config parser, as POST /api/commands, PATCH /api/config
// and a plant change reach it. Bytes -> JSON -> parse_command (simulator and hardware),
// parse_settings_patch (live and experiment scope), parse_plant_patch. InputError is the only
// exception any of them may throw; whatever they accept must be valid, finite, what the input
// said (fuzz_checks.hpp's merge-patch model), survive a round trip, and drive the loop and the
// simulator for 80 samples with a finite voltage within the limit.

#include <cstddef>
#include <cstdint>
#include <optional>

#include "drivers/sim/sim_motor.hpp"
#include "fuzz/fuzz_checks.hpp"
#include "fuzz/json_mutator.hpp"
#include "server/experiment.hpp"
#include "server/json_settings.hpp"
#include "server/runner.hpp"

using namespace selftune;
using namespace selftune::fuzz;

namespace {

constexpr std::size_t kMaxBody = 64 * 1024;  // the HTTP API's body limit
constexpr int kStepsBefore = 20;             // samples on the old settings before the command
constexpr int kStepsAfter = 60;

bool has_key(const json& command, const char* key) {
  if (command.is_object()) return command.contains(key);
  if (command.is_array()) {
    for (const auto& element : command) {
      if (element.is_object() && element.contains(key)) return true;
    }
  }
  return false;
}

/// The simulator's reading stays finite for a plant the parser accepted.
double read_checked(SimMotor& sim, const char* where) {
  const double y = sim.read();
  SELFTUNE_FUZZ_CHECK("sim_finite", std::isfinite(y),
                      std::string(where) + ": simulator angle not finite for the accepted plant " +
                          show(to_json(sim.settings())));
  return y;
}

/// As the server does: the loop runs on the current settings, the command is applied between
/// two samples and the simulator changes plant (run_experiment with one event, which is how
/// the server applies it too); and a loop started afresh on the new settings and plant.
void run_loop(const LoopSettings& current, const SimPlantSettings& plant_current, const ParsedCommand& command,
              const json& source) {
  const LoopSettings& next = command.loop.settings;
  Experiment ex;
  ex.settings = current;
  ex.plant = plant_current;
  ex.duration = (kStepsBefore + kStepsAfter - 1) * current.sample_time;
  ex.events.push_back(ExperimentEvent{kStepsBefore * current.sample_time, command, source});
  run_experiment(ex, [&](const Sample& s) {
    const bool after = s.n >= kStepsBefore;
    SELFTUNE_FUZZ_CHECK("sim_finite", std::isfinite(s.y),
                        "simulator angle not finite at n " + std::to_string(s.n) + " for the plant " +
                            show(to_json(after && command.plant ? *command.plant : plant_current)));
    check_sample(s, after ? next.voltage_limit : current.voltage_limit, after ? "after the command" : "before it");
    SELFTUNE_FUZZ_CHECK("apply", !after || (s.r == next.setpoint && s.mode == next.mode),
                        "the loop did not apply a command parsed in live scope");
  });

  Experiment fresh;
  fresh.settings = next;
  fresh.plant = command.plant ? *command.plant : plant_current;
  fresh.duration = (kStepsAfter - 1) * next.sample_time;
  run_experiment(fresh, [&](const Sample& s) {
    SELFTUNE_FUZZ_CHECK("sim_finite", std::isfinite(s.y),
                        "simulator angle not finite at n " + std::to_string(s.n) + " for the plant " +
                            show(to_json(fresh.plant)));
    check_sample(s, next.voltage_limit, "fresh loop");
  });
}

void check_command(const json& j, const ParsedCommand& parsed, const LoopSettings& current,
                   const SimPlantSettings& plant_current) {
  check_accepted_settings(parsed.loop.settings, "parse_command");
  const ExpectedCommand expected = expected_command(j, to_json(current), to_json(plant_current));
  const json actual = to_json(parsed.loop.settings);
  SELFTUNE_FUZZ_CHECK("model", same(expected.settings, actual),
                      "parse_command settings differ from the input merged onto the current settings:\n     input    " +
                          show(j) + "\n     expected " + show(expected.settings) + "\n     actual   " + show(actual));
  SELFTUNE_FUZZ_CHECK("model", expected.reset_estimator == parsed.loop.reset_estimator,
                      "reset_estimator differs from the input " + show(j));
  SELFTUNE_FUZZ_CHECK("model", expected.plant.is_null() != parsed.plant.has_value(),
                      "a plant change without a plant key or the other way round: " + show(j));
  if (parsed.plant) {
    check_accepted_plant(*parsed.plant, "parse_command plant");
    const json plant_actual = to_json(*parsed.plant);
    SELFTUNE_FUZZ_CHECK("model", same(expected.plant, plant_actual),
                        "parse_command plant differs from the input merged onto the current plant:\n     input    " +
                            show(j) + "\n     expected " + show(expected.plant) + "\n     actual   " + show(plant_actual));
  }
}

}  // namespace

SELFTUNE_FUZZ_JSON_MUTATOR

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size > kMaxBody) return 0;
  json j;
  if (!parse_bytes(data, size, j)) return 0;

  const LoopSettings current{};
  const SimPlantSettings plant_current{};

  // POST /api/commands with the simulator driver.
  std::optional<ParsedCommand> with_sim;
  try {
    with_sim = parse_command(j, current, &plant_current, SettingsScope::live);
  } catch (const InputError&) {
  }
  if (with_sim) {
    check_command(j, *with_sim, current, plant_current);
    try {
      const ParsedCommand again = parse_command(as_signed(j), current, &plant_current, SettingsScope::live);
      SELFTUNE_FUZZ_CHECK("int_repr", same(to_json(again.loop.settings), to_json(with_sim->loop.settings)) &&
                                          again.plant.has_value() == with_sim->plant.has_value() &&
                                          (!again.plant || same(to_json(*again.plant), to_json(*with_sim->plant))),
                          "parse_command reads signed integers differently: " + show(j));
    } catch (const InputError& e) {
      SELFTUNE_FUZZ_CHECK("int_repr", false,
                          "parse_command refuses the command with signed integers: " + std::string(e.what()) + ": " + show(j));
    }
    run_loop(current, plant_current, *with_sim, j);
  }

  // The same with a hardware driver: a "plant" key is refused, anything else is unchanged.
  std::optional<ParsedCommand> without_sim;
  try {
    without_sim = parse_command(j, current, nullptr, SettingsScope::live);
  } catch (const InputError&) {
  }
  if (without_sim) {
    SELFTUNE_FUZZ_CHECK("hardware", !has_key(j, "plant") && with_sim,
                        "accepted without the simulator but not with it, or with a plant key: " + show(j));
    SELFTUNE_FUZZ_CHECK("hardware", same(to_json(without_sim->loop.settings), to_json(with_sim->loop.settings)),
                        "the driver changed how a command without plant is read: " + show(j));
  } else if (with_sim) {
    SELFTUNE_FUZZ_CHECK("hardware", has_key(j, "plant"), "refused without the simulator but has no plant key: " + show(j));
  }

  // PATCH /api/config (live) and --config / experiment settings (experiment scope).
  std::optional<LoopSettings> live, experiment;
  try {
    live = parse_settings_patch(j, current, SettingsScope::live);
  } catch (const InputError&) {
  }
  try {
    experiment = parse_settings_patch(j, current, SettingsScope::experiment);
  } catch (const InputError&) {
  }
  if (live) {
    check_accepted_settings(*live, "parse_settings_patch live");
    SELFTUNE_FUZZ_CHECK("scope", experiment.has_value(), "accepted in live scope but not in experiment scope: " + show(j));
    SELFTUNE_FUZZ_CHECK("scope", same(to_json(*live), to_json(*experiment)),
                        "live and experiment scope read the same patch differently: " + show(j));
    // A non-empty settings patch is a valid command with the same effect, and the other way round.
    if (!j.empty()) {
      SELFTUNE_FUZZ_CHECK("command", with_sim && same(to_json(with_sim->loop.settings), to_json(*live)),
                          "a valid live settings patch is not the same valid command: " + show(j));
    }
  } else if (with_sim && j.is_object() && !has_key(j, "plant") && !has_key(j, "reset_estimator")) {
    SELFTUNE_FUZZ_CHECK("command", false, "a valid command without plant or reset is refused as a settings patch: " + show(j));
  }
  if (experiment) {
    check_accepted_settings(*experiment, "parse_settings_patch experiment");
    try {
      const LoopSettings again = parse_settings_patch(as_signed(j), current, SettingsScope::experiment);
      SELFTUNE_FUZZ_CHECK("int_repr", same(to_json(again), to_json(*experiment)),
                          "parse_settings_patch reads signed integers differently: " + show(j));
    } catch (const InputError& e) {
      SELFTUNE_FUZZ_CHECK("int_repr", false,
                          "parse_settings_patch refuses the patch with signed integers: " + std::string(e.what()) + ": " +
                              show(j));
    }
    const json expected = expected_settings(j, to_json(current));
    const json actual = to_json(*experiment);
    SELFTUNE_FUZZ_CHECK("model", same(expected, actual),
                        "parse_settings_patch differs from the input merged onto the defaults:\n     input    " + show(j) +
                            "\n     expected " + show(expected) + "\n     actual   " + show(actual));
  }

  // A plant patch on its own ("plant" section of --config).
  std::optional<SimPlantSettings> plant;
  try {
    plant = parse_plant_patch(j, plant_current);
  } catch (const InputError&) {
  }
  if (plant) {
    check_accepted_plant(*plant, "parse_plant_patch");
    try {
      const SimPlantSettings again = parse_plant_patch(as_signed(j), plant_current);
      SELFTUNE_FUZZ_CHECK("int_repr", same(to_json(again), to_json(*plant)),
                          "parse_plant_patch reads signed integers differently: " + show(j));
    } catch (const InputError& e) {
      SELFTUNE_FUZZ_CHECK("int_repr", false,
                          "parse_plant_patch refuses the patch with signed integers: " + std::string(e.what()) + ": " +
                              show(j));
    }
    const json expected = expected_plant(j, to_json(plant_current));
    const json actual = to_json(*plant);
    SELFTUNE_FUZZ_CHECK("model", same(expected, actual),
                        "parse_plant_patch differs from the input merged onto the defaults:\n     input    " + show(j) +
                            "\n     expected " + show(expected) + "\n     actual   " + show(actual));
    // As serve --config does: the plant must also discretize at the period.
    bool simulable = true;
    try {
      json_detail::check_plant_at(*plant, current.sample_time, "plant.");
    } catch (const InputError&) {
      simulable = false;
    }
    if (simulable) {
      SimMotor sim(*plant, current.sample_time);
      for (int i = 0; i < kStepsAfter; ++i) {
        read_checked(sim, "parse_plant_patch");
        sim.write(current.voltage_limit);  // full voltage: the worst case for overflow
      }
    }
  }
  return 0;
}
