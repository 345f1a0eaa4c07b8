// Every validation error path of the shared command/settings parser.
#include <doctest/doctest.h>

#include <algorithm>
#include <chrono>

#include "server/json_settings.hpp"

using namespace selftune;
using nlohmann::json;

namespace {

/// Expects the command to be refused naming `field`; returns the message.
std::string refused(const json& command, const std::string& field, SettingsScope scope = SettingsScope::live) {
  const LoopSettings current;
  const SimPlantSettings plant;
  try {
    parse_command(command, current, &plant, scope);
  } catch (const InputError& e) {
    CHECK_MESSAGE(e.field() == field, command.dump() << " -> " << e.field() << ": " << e.what());
    return e.what();
  }
  FAIL("accepted " << command.dump());
  return "";
}

}  // namespace

TEST_CASE("valid commands change exactly what they name") {
  const LoopSettings current;
  const SimPlantSettings plant;
  auto c = parse_command(json::parse(R"({"setpoint": 1.5, "prbs": {"enabled": true, "amplitude": 0.2}})"), current, &plant);
  CHECK(c.loop.settings.setpoint == 1.5);
  CHECK(c.loop.settings.prbs.enabled);
  CHECK(c.loop.settings.prbs.config.amplitude == 0.2);
  CHECK(c.loop.settings.prbs.config.bits == 5);
  CHECK_FALSE(c.loop.reset_estimator);
  CHECK_FALSE(c.plant);

  c = parse_command(json::parse(R"([{"mode": "auto"}, {"reset_estimator": true}, {"pole_placement": {"form": "2dof", "zeta": 0.8}}])"),
                    current, &plant);
  CHECK(c.loop.settings.mode == Mode::automatic);
  CHECK(c.loop.reset_estimator);
  CHECK(c.loop.settings.pole_placement.form == ControllerForm::two_dof);
  CHECK(c.loop.settings.pole_placement.zeta == 0.8);
  CHECK(c.loop.settings.pole_placement.wn == current.pole_placement.wn);

  c = parse_command(json::parse(R"({"plant": {"Jm": 0.0038, "load_torque": 0.01}})"), current, &plant);
  REQUIRE(c.plant);
  CHECK(c.plant->motor.Jm == 0.0038);
  CHECK(c.plant->load_torque == 0.01);
  CHECK(c.plant->motor.La == plant.motor.La);
  c = parse_command(json::parse(R"({"plant": {"motor": {"Kb": 0.2}}})"), current, &plant);
  CHECK(c.plant->motor.Kb == 0.2);

  c = parse_command(json::parse(R"({"estimator": {"method": "iv", "iv_prefilter": 0.1}, "supervisor": {"converge_max_std": 0.05}})"),
                    current, &plant);
  CHECK(c.loop.settings.estimator.method == EstimatorMethod::iv);
  CHECK(c.loop.settings.estimator.iv_prefilter == 0.1);
  CHECK(c.loop.settings.supervisor.converge_max_std == 0.05);
  CHECK(current.estimator.method == EstimatorMethod::erls);  // the paper's, by default

  c = parse_command(json::parse(R"({"estimator": {"lambda": 0.98, "forgetting": "directional"}, "identification": true,
                                    "pd": {"kp": 1, "kd": 2, "alpha": 0.2}, "voltage_limit": 5})"),
                    current, &plant);
  CHECK(c.loop.settings.estimator.erls.lambda == 0.98);
  CHECK(c.loop.settings.estimator.erls.forgetting == Forgetting::directional);
  CHECK(c.loop.settings.pd.kp == 1.0);
  CHECK(c.loop.settings.voltage_limit == 5.0);
}

TEST_CASE("prbs.amplitude \"auto\" starts from the amplitude set before, and a number turns it off") {
  const LoopSettings base;
  const LoopSettings with_auto =
      parse_settings_patch({{"prbs", {{"amplitude", "auto"}, {"max_amplitude", 2.5}}}}, base, SettingsScope::live, "");
  CHECK(with_auto.prbs.auto_amplitude);
  CHECK(with_auto.prbs.config.amplitude == base.prbs.config.amplitude);
  CHECK(with_auto.prbs.max_amplitude == 2.5);
  CHECK(to_json(with_auto)["prbs"]["amplitude"] == "auto");
  const LoopSettings fixed = parse_settings_patch({{"prbs", {{"amplitude", 0.7}}}}, with_auto, SettingsScope::live, "");
  CHECK_FALSE(fixed.prbs.auto_amplitude);
  CHECK(fixed.prbs.config.amplitude == 0.7);
  CHECK(to_json(fixed)["prbs"]["amplitude"] == 0.7);
}

TEST_CASE("every field rejects out-of-range values, naming the field") {
  CHECK(refused({{"estimator", {{"lambda", 2}}}}, "estimator.lambda") == "estimator.lambda 2 must be in (0, 1]");
  refused({{"estimator", {{"lambda", 0}}}}, "estimator.lambda");
  refused({{"estimator", {{"delta", -1}}}}, "estimator.delta");
  refused({{"estimator", {{"trace_bound_factor", 0.5}}}}, "estimator.trace_bound_factor");
  refused({{"estimator", {{"excitation_threshold", -0.1}}}}, "estimator.excitation_threshold");
  refused({{"estimator", {{"excitation_window", 0}}}}, "estimator.excitation_window");
  refused({{"estimator", {{"freeze_after", 0}}}}, "estimator.freeze_after");
  refused({{"estimator", {{"theta0", {1, 2, 3}}}}}, "estimator.theta0");
  refused({{"estimator", {{"theta0", {1, 2, 3, "x"}}}}}, "estimator.theta0[3]");
  refused({{"estimator", {{"theta0", {1, 2, 3, 1e7}}}}}, "estimator.theta0[3]");
  refused({{"estimator", {{"forgetting", "sometimes"}}}}, "estimator.forgetting");
  refused({{"estimator", {{"freeze_on_low_excitation", 1}}}}, "estimator.freeze_on_low_excitation");
  CHECK(refused({{"estimator", {{"method", "ls"}}}}, "estimator.method") ==
        "estimator.method \"ls\" must be \"erls\" or \"iv\"");
  refused({{"estimator", {{"method", 1}}}}, "estimator.method");
  CHECK(refused({{"estimator", {{"method", "iv"}, {"forgetting", "directional"}}}}, "estimator.method") ==
        "estimator.method \"iv\" needs estimator.forgetting \"exponential\"");
  refused({{"estimator", {{"iv_prefilter", -0.1}}}}, "estimator.iv_prefilter");
  refused({{"estimator", {{"iv_prefilter", 1e4}}}}, "estimator.iv_prefilter");
  refused({{"estimator", {{"iv_prefilter", "0.2"}}}}, "estimator.iv_prefilter");
  refused({{"prbs", {{"bits", 1}}}}, "prbs.bits");
  refused({{"prbs", {{"bits", 17}}}}, "prbs.bits");
  refused({{"prbs", {{"amplitude", -0.3}}}}, "prbs.amplitude");
  refused({{"prbs", {{"seed", 40}}}}, "prbs.seed");
  refused({{"prbs", {{"seed", -1}}}}, "prbs.seed");
  refused({{"prbs", {{"divider", 0}}}}, "prbs.divider");
  CHECK(refused({{"prbs", {{"amplitude", "loud"}}}}, "prbs.amplitude") ==
        "prbs.amplitude \"loud\" must be a number of volts or \"auto\"");
  refused({{"prbs", {{"max_amplitude", 0}}}}, "prbs.max_amplitude");
  refused({{"prbs", {{"max_amplitude", "auto"}}}}, "prbs.max_amplitude");
  refused({{"prbs", {{"enabled", "yes"}}}}, "prbs.enabled");
  refused({{"pd", {{"alpha", 1}}}}, "pd.alpha");
  refused({{"pd", {{"kp", 1e5}}}}, "pd.kp");
  refused({{"pd", {{"kd", -1e5}}}}, "pd.kd");
  // A PD against the settings' own gain sign is positive feedback (issue 14's third reproducer
  // with gain_sign 1 drove the motor to -846 rad at -10 V).
  CHECK(refused({{"pd", {{"kp", -0.5}}}}, "pd.kp") ==
        "pd.kp -0.5 has the sign opposite to supervisor.gain_sign 1: that PD would push the motor away from the "
        "setpoint");
  refused({{"pd", {{"kd", -2.5}}}}, "pd.kd");
  refused({{"supervisor", {{"gain_sign", -1}}}}, "pd.kp");
  {
    const LoopSettings reversed = parse_command(
        {{"supervisor", {{"gain_sign", -1}}}, {"pd", {{"kp", -0.5}, {"kd", 0}}}}, LoopSettings{}, nullptr,
        SettingsScope::live).loop.settings;
    CHECK(reversed.pd.kp == -0.5);
    CHECK(reversed.supervisor.gain_sign == -1);
  }
  refused({{"pole_placement", {{"zeta", 0}}}}, "pole_placement.zeta");
  refused({{"pole_placement", {{"wn", -1}}}}, "pole_placement.wn");
  // Beyond pi / Ts: the limit is rounded for reading, and says so.
  CHECK(refused({{"pole_placement", {{"wn", 100}}}}, "pole_placement.wn").find("[0.1, about 62.8319)") != std::string::npos);
  refused({{"pole_placement", {{"form", "3dof"}}}}, "pole_placement.form");
  refused({{"pole_placement", {{"min_rcond", 1}}}}, "pole_placement.min_rcond");
  refused({{"pole_placement", {{"observer_pole", 1}}}}, "pole_placement.observer_pole");
  refused({{"safety", {{"runaway_after", -1}}}}, "safety.runaway_after");
  refused({{"pole_placement", {{"observer_pole", -0.1}}}}, "pole_placement.observer_pole");
  refused({{"pole_placement", {{"observer_pole", "0.5"}}}}, "pole_placement.observer_pole");
  refused({{"supervisor", {{"gain_sign", 0}}}}, "supervisor.gain_sign");
  refused({{"supervisor", {{"converge_window", -1}}}}, "supervisor.converge_window");
  refused({{"supervisor", {{"converge_tolerance", 0}}}}, "supervisor.converge_tolerance");
  CHECK(refused({{"supervisor", {{"converge_max_std", -0.05}}}}, "supervisor.converge_max_std") ==
        "supervisor.converge_max_std -0.05 must be in [0, 1000]");
  refused({{"supervisor", {{"converge_max_std", true}}}}, "supervisor.converge_max_std");
  refused({{"setpoint", 1e5}}, "setpoint");
  refused({{"voltage_limit", 0}}, "voltage_limit");
  refused({{"mode", "manual"}}, "mode");
  refused({{"identification", "on"}}, "identification");
  refused({{"reset_estimator", 1}}, "reset_estimator");
  refused({{"plant", {{"Jm", 0}}}}, "plant.motor.Jm");
  refused({{"plant", {{"noise_std", -1}}}}, "plant.noise_std");
  refused({{"plant", {{"motor", {{"Ra", "1"}}}}}}, "plant.motor.Ra");
  refused({{"plant", {{"seed", -2}}}}, "plant.seed");
}

TEST_CASE("wrong types, unknown fields, non-finite numbers and empty commands") {
  refused({{"setpoint", "1"}}, "setpoint");
  refused({{"setpoint", nullptr}}, "setpoint");
  refused({{"setpoint", true}}, "setpoint");
  refused({{"setpoint", json::array({1})}}, "setpoint");
  CHECK(refused({{"setpont", 1}}, "setpont") == "unknown field setpont");
  refused({{"estimator", {{"lamda", 0.9}}}}, "estimator.lamda");
  refused({{"prbs", 1}}, "prbs");
  refused({{"prbs", {{"bits", 5.5}}}}, "prbs.bits");
  refused({{"prbs", {{"bits", 1e30}}}}, "prbs.bits");
  refused({{"setpoint", std::numeric_limits<double>::infinity()}}, "setpoint");
  refused({{"setpoint", std::nan("")}}, "setpoint");
  CHECK_THROWS_AS(json::parse("{\"setpoint\": 1e400}"), json::out_of_range);  // refused by the parser itself
  refused(json::object(), "");
  refused(json::array(), "");
  refused(json(3), "");
  refused(json::parse(R"([{"setpoint": 1}, {"pd": {"alpha": 7}}])"), "[1].pd.alpha");
}

TEST_CASE("the live loop refuses settings that need a restart, experiments accept them") {
  refused({{"sample_time", 0.01}}, "sample_time");
  refused({{"estimator", {{"order", 3}}}}, "estimator.order");
  const LoopSettings current;
  const SimPlantSettings plant;
  // Repeating the current value is fine.
  CHECK_NOTHROW(parse_command({{"sample_time", 0.05}}, current, &plant));
  const auto s = parse_settings_patch({{"sample_time", 0.01}, {"estimator", {{"order", 3}}}}, current,
                                      SettingsScope::experiment);
  CHECK(s.sample_time == 0.01);
  CHECK(s.estimator.order == 3);
  refused({{"estimator", {{"order", 4}}}}, "estimator.order", SettingsScope::experiment);
  refused({{"sample_time", 20}}, "sample_time", SettingsScope::experiment);
}

TEST_CASE("plant commands need the simulator") {
  const LoopSettings current;
  try {
    parse_command({{"plant", {{"Jm", 0.004}}}}, current, nullptr);
    FAIL("accepted a plant command without the simulator");
  } catch (const InputError& e) {
    CHECK(e.field() == "plant");
  }
}

TEST_CASE("a refused command leaves the caller's settings untouched") {
  LoopSettings current;
  current.setpoint = 0.5;
  const SimPlantSettings plant;
  CHECK_THROWS_AS(parse_command(json::parse(R"({"setpoint": 2.0, "pd": {"alpha": 3}})"), current, &plant), InputError);
  CHECK(current.setpoint == 0.5);
  CHECK(current.pd.alpha == 0.1);
}

TEST_CASE("settings round-trip through JSON") {
  LoopSettings s;
  s.setpoint = 0.25;
  s.mode = Mode::automatic;
  s.estimator.erls.lambda = 0.97;
  s.estimator.theta0 = {-1.8, 0.8, 0.04, 0.04};
  s.pole_placement.form = ControllerForm::two_dof;
  s.prbs.config.bits = 7;
  s.prbs.enabled = true;
  const json j = to_json(s);
  const LoopSettings back = parse_settings_patch(j, LoopSettings{}, SettingsScope::experiment);
  CHECK(to_json(back) == j);
  CHECK(back.mode == Mode::automatic);
  CHECK(back.prbs.config.bits == 7);
  SimPlantSettings p;
  p.motor.Jm = 0.004;
  p.noise_std = 0.002;
  CHECK(to_json(parse_plant_patch(to_json(p), SimPlantSettings{})) == to_json(p));
}

TEST_CASE("inputs the fuzzer found: refused cleanly") {
  // 2^64 - 1 must not wrap to -1 and pass as a valid gain sign.
  refused(json::parse(R"({"supervisor": {"gain_sign": 18446744073709551615}})"), "supervisor.gain_sign");
  refused(json::parse(R"({"prbs": {"bits": 18446744073709551615}})"), "prbs.bits");
  // theta0 sized by an order not validated yet must not write past the 6-entry array.
  refused(json::parse(R"({"estimator": {"order": 4, "theta0": [0, 0, 0, 0, 0, 0, 0, 0]}})"), "estimator.order",
          SettingsScope::experiment);
  // Motors no simulator can discretize.
  refused(json::parse(R"({"plant": {"Kb": 1e30}})"), "plant.motor.Kb");
  refused(json::parse(R"({"plant": {"La": 5e-324}})"), "plant.motor.La");
  refused(json::parse(R"({"plant": {"quantization": 5e-324, "initial_angle": 1}})"), "plant.quantization");
  // Nesting deep enough to overflow a recursive copy.
  std::string deep = "{\"setpoint\": ";
  for (int i = 0; i < 100000; ++i) deep += '[';
  CHECK_THROWS_AS(parse_json_text(deep), InputError);
  json nested = 1.0;
  for (int i = 0; i < 40; ++i) nested = json::array({nested});
  refused({{"setpoint", nested}}, "");
  // A huge but valid seed is an unsigned 64-bit number, and it is kept exactly.
  const LoopSettings current;
  const SimPlantSettings plant;
  const auto c = parse_command(json::parse(R"({"plant": {"seed": 18446744073709551615}})"), current, &plant);
  CHECK(c.plant->seed == 18446744073709551615ull);
}

TEST_CASE("integers built in code (signed) read the same as parsed ones (unsigned)") {
  const LoopSettings current;
  const SimPlantSettings plant;
  json built = {{"plant", {{"seed", std::int64_t{7}}}}, {"prbs", {{"bits", std::int64_t{7}}}}};
  const auto c = parse_command(built, current, &plant);
  CHECK(c.plant->seed == 7);
  CHECK(c.loop.settings.prbs.config.bits == 7);
  refused({{"plant", {{"seed", std::int64_t{-1}}}}}, "plant.seed");
}

TEST_CASE("rig plants: a preset first whatever the key order, then the keys beside it, every field checked") {
  const LoopSettings current;
  const SimPlantSettings ideal;
  // "preset" after a key it would otherwise overwrite: the key still wins.
  const auto parsed = parse_command(json::parse(R"({"plant": {"noise_std": 0.001, "preset": "lab-servo"}})"), current, &ideal);
  REQUIRE(parsed.plant);
  const SimPlantSettings lab = *sim_plant_preset("lab-servo");
  CHECK(parsed.plant->noise_std == 0.001);
  CHECK(parsed.plant->friction.static_torque == lab.friction.static_torque);
  CHECK(parsed.plant->backlash == lab.backlash);
  CHECK(parsed.plant->sensor_dead_band == lab.sensor_dead_band);
  // Nested and flat keys, and the round trip of every rig field.
  const auto patched = parse_plant_patch(
      json::parse(R"({"friction": {"coulomb": 0.01, "static": 0.02, "stribeck_speed": 0.5}, "dead_zone": 0.2,
                      "backlash": 0.01, "sensor_bias": -0.003, "sensor_dead_band": 0.2, "substep": 2e-4})"),
      ideal);
  CHECK(patched.friction.coulomb == 0.01);
  CHECK(patched.friction.stribeck_speed == 0.5);
  CHECK(patched.sensor_bias == -0.003);
  CHECK(patched.substep == 2e-4);
  CHECK(to_json(parse_plant_patch(to_json(patched), SimPlantSettings{})) == to_json(patched));
  CHECK(to_json(parse_plant_patch(to_json(lab), SimPlantSettings{})) == to_json(lab));

  CHECK(refused({{"plant", {{"preset", "quanser"}}}}, "plant.preset").find("ideal or lab-servo") != std::string::npos);
  refused({{"plant", {{"preset", 3}}}}, "plant.preset");
  refused({{"plant", {{"friction", {{"coulomb", 0.05}, {"static", 0.01}}}}}}, "plant.friction.static");
  refused({{"plant", {{"friction", {{"static", -1}}}}}}, "plant.friction.static");
  refused({{"plant", {{"friction", {{"viscous", 1}}}}}}, "plant.friction.viscous");
  refused({{"plant", {{"friction", 0.1}}}}, "plant.friction");
  refused({{"plant", {{"dead_zone", -0.1}}}}, "plant.dead_zone");
  refused({{"plant", {{"backlash", 4}}}}, "plant.backlash");
  refused({{"plant", {{"sensor_dead_band", 3.2}}}}, "plant.sensor_dead_band");
  refused({{"plant", {{"sensor_bias", nullptr}}}}, "plant.sensor_bias");
  refused({{"plant", {{"substep", 1e-6}}}}, "plant.substep");
  // A substep valid alone but too fine for a long sample.
  LoopSettings slow;
  slow.sample_time = 5.0;
  slow.pole_placement.wn = 0.1;
  try {
    parse_command(json::parse(R"({"plant": {"backlash": 0.01, "substep": 1e-5}})"), slow, &ideal);
    FAIL("accepted 500000 substeps a sample");
  } catch (const InputError& e) {
    CHECK(e.field() == "plant.substep");
  }
}

TEST_CASE("rig plants: what an adversarial session found accepted, refused or awkward") {
  const LoopSettings current;
  const SimPlantSettings ideal;
  // friction.coulomb alone: static is raised to it (breaking away takes at least as much).
  auto parsed = parse_command(json::parse(R"({"plant": {"friction": {"coulomb": 0.01}}})"), current, &ideal);
  REQUIRE(parsed.plant);
  CHECK(parsed.plant->friction.coulomb == 0.01);
  CHECK(parsed.plant->friction.static_torque == 0.01);
  // ... and a larger static already set (the lab-servo preset's) stays.
  parsed = parse_command(json::parse(R"({"plant": {"preset": "lab-servo", "friction": {"coulomb": 0.01}}})"), current, &ideal);
  CHECK(parsed.plant->friction.static_torque == sim_plant_preset("lab-servo")->friction.static_torque);
  // A dead zone the voltage limit never passes.
  CHECK(refused({{"plant", {{"dead_zone", 20}}}}, "plant.dead_zone").find("must be below plant.voltage_limit 10 V") !=
        std::string::npos);
  refused({{"plant", {{"dead_zone", 10}}}}, "plant.dead_zone");
  refused({{"plant", {{"dead_zone", 1}, {"voltage_limit", 0.5}}}}, "plant.dead_zone");
  // Subnormal values are 0 (off) or a mistake.
  for (const char* field : {"dead_zone", "backlash", "sensor_dead_band", "noise_std", "quantization"}) {
    CHECK(refused({{"plant", {{field, 1e-320}}}}, std::string("plant.") + field).find("must be 0 (off) or at least 1e-12") !=
          std::string::npos);
  }
  refused({{"plant", {{"friction", {{"coulomb", 1e-320}}}}}}, "plant.friction.coulomb");
  refused({{"plant", {{"friction", {{"static", 1e-320}}}}}}, "plant.friction.static");
  // A setpoint outside what a potentiometer reads: the field that made it so is named.
  refused({{"plant", {{"sensor_dead_band", 0.2}}}, {"setpoint", 3.1}}, "setpoint");
  CHECK_NOTHROW(parse_command(json::parse(R"({"plant": {"sensor_dead_band": 0.2}, "setpoint": 3.0})"), current, &ideal));
  CHECK_NOTHROW(parse_command(json::parse(R"({"setpoint": 4})"), current, &ideal));  // no dead band: any angle
  const SimPlantSettings lab = *sim_plant_preset("lab-servo");
  try {
    parse_command(json::parse(R"({"setpoint": -3.1})"), current, &lab);
    FAIL("accepted a setpoint in the lab-servo potentiometer's gap");
  } catch (const InputError& e) {
    CHECK(e.field() == "setpoint");
    MESSAGE(e.what());
    CHECK(std::string(e.what()).find("outside what the sensor reads") != std::string::npos);
  }
  LoopSettings far = current;
  far.setpoint = 4.0;
  try {
    parse_command(json::parse(R"({"plant": {"preset": "lab-servo"}})"), far, &ideal);
    FAIL("accepted a potentiometer that cannot read the setpoint");
  } catch (const InputError& e) {
    CHECK(e.field() == "plant.sensor_dead_band");
  }
  // The bias moves the range with it.
  CHECK_NOTHROW(parse_command(json::parse(R"({"plant": {"sensor_dead_band": 0.2, "sensor_bias": 1}, "setpoint": 4})"),
                              current, &ideal));
}

TEST_CASE("a long array of objects parses in linear time (the event list of a long experiment)") {
  // Found by an adversarial session: 400 000 events took 50 s, the parser's callback scanning
  // the array at every object's end. Four times the events must take about four times as long.
  const auto text_of = [](std::size_t n) {
    std::string text = "[";
    for (std::size_t i = 0; i < n; ++i) text += (i ? ",{\"t\":0,\"setpoint\":1}" : "{\"t\":0,\"setpoint\":1}");
    return text + "]";
  };
  const auto seconds = [](const std::string& text) {
    double best = 1e9;
    for (int attempt = 0; attempt < 3; ++attempt) {
      const auto start = std::chrono::steady_clock::now();
      const json parsed = parse_json_text(text);
      CHECK(parsed.size() > 0);
      best = std::min(best, std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count());
    }
    return best;
  };
  const double small = seconds(text_of(25'000)), large = seconds(text_of(100'000));
  MESSAGE("25 000 objects: " << small << " s, 100 000: " << large << " s");
  CHECK(large < 12.0 * small + 0.05);  // quadratic: 16 times
  // The duplicate-key and depth checks still hold.
  try {
    parse_json_text(R"([{"t": 0}, {"t": 1, "t": 2}])");
    FAIL("accepted a duplicate key");
  } catch (const InputError& e) {
    CHECK(e.field() == "[1].t");
  }
  CHECK_THROWS_AS(parse_json_text(std::string(40, '[') + std::string(40, ']')), InputError);
}
