#include <doctest/doctest.h>

#include <filesystem>
#include <fstream>

#include "server/experiment.hpp"

using namespace selftune;
using nlohmann::json;

namespace {

std::string refused(const std::string& text) {
  try {
    parse_experiment(json::parse(text));
  } catch (const InputError& e) {
    return e.field();
  }
  FAIL("accepted " << text);
  return "";
}

}  // namespace

TEST_CASE("defaults are the paper's values") {
  const Experiment ex = parse_experiment(json::parse(R"({"events": []})"));
  CHECK(ex.settings.sample_time == 0.05);
  CHECK(ex.settings.estimator.erls.lambda == 0.95);
  CHECK(ex.settings.estimator.erls.delta == 1e-3);
  CHECK(ex.settings.prbs.config.bits == 5);
  CHECK(ex.settings.prbs.config.amplitude == 0.3);
  CHECK(ex.settings.pd.kp == 0.5);
  CHECK(ex.plant.motor.Jm == 0.0019);
  CHECK(ex.plant.voltage_limit == 10.0);
}

TEST_CASE("the ARCHITECTURE.md example parses, events sorted and validated in order") {
  const Experiment ex = parse_experiment(json::parse(R"({
    "name": "paper-identification", "sample_time": 0.05, "duration": 50,
    "plant": {"motor": {"La": 0.56e-3, "Ra": 1.35, "Jm": 0.0019, "Bm": 0.000792, "Kb": 0.10, "Km": 0.1},
              "noise_std": 0.0, "seed": 1, "voltage_limit": 10.0},
    "estimator": {"order": 2, "lambda": 0.95, "delta": 1e-3},
    "prbs": {"bits": 5, "amplitude": 0.3},
    "pd": {"kp": 0.5, "kd": 2.5, "alpha": 0.1},
    "pole_placement": {"zeta": 0.9, "wn": 4.0},
    "mode": "pd",
    "events": [
      {"t": 5,  "identification": true, "prbs": {"enabled": true}},
      {"t": 0,  "setpoint": 1.0},
      {"t": 25, "prbs": {"enabled": false}},
      {"t": 30, "mode": "adaptive"},
      {"t": 32, "setpoint": 2.0},
      {"t": 45, "plant": {"Jm": 0.0038}}
    ]})"));
  REQUIRE(ex.events.size() == 6);
  CHECK(ex.events[0].t == 0);
  CHECK(ex.events[1].t == 5);
  CHECK(ex.events[1].command.loop.settings.setpoint == 1.0);  // carries the earlier event
  CHECK(ex.events[5].command.plant->motor.Jm == 0.0038);
  CHECK(ex.events[5].command.loop.settings.mode == Mode::adaptive);
}

TEST_CASE("clear_fault in an event: the server's action, alone or beside settings, the settings carried on") {
  const Experiment ex = parse_experiment(json::parse(R"({"setpoint": 0.5, "events": [
      {"t": 1, "clear_fault": true},
      {"t": 2, "clear_fault": true, "setpoint": 1.5},
      {"t": 3, "clear_fault": false}]})"));
  REQUIRE(ex.events.size() == 3);
  CHECK(ex.events[0].clear_fault);
  CHECK(ex.events[0].command.loop.settings.setpoint == 0.5);
  CHECK_FALSE(ex.events[0].command.plant);
  CHECK(ex.events[0].source == json{{"clear_fault", true}});  // logged as written, for replay
  CHECK(ex.events[1].clear_fault);
  CHECK(ex.events[1].command.loop.settings.setpoint == 1.5);
  CHECK_FALSE(ex.events[2].clear_fault);  // false asks nothing, as in POST /api/commands
  CHECK(ex.events[2].command.loop.settings.setpoint == 1.5);
  CHECK(refused(R"({"events": [{"t": 1, "clear_fault": 1}]})") == "events[0].clear_fault");
  CHECK(refused(R"({"events": [{"t": 1, "clear_fault": true, "setpoint": "x"}]})") == "events[0].setpoint");
}

TEST_CASE("bad experiments name the field") {
  CHECK(refused(R"({"duraton": 5})") == "duraton");
  CHECK(refused(R"({"duration": -1})") == "duration");
  CHECK(refused(R"({"duration": "5"})") == "duration");
  CHECK(refused(R"({"sample_time": 0})") == "sample_time");
  CHECK(refused(R"({"estimator": {"lambda": 1.5}})") == "estimator.lambda");
  CHECK(refused(R"({"plant": {"motor": {"Jm": -1}}})") == "plant.motor.Jm");
  CHECK(refused(R"({"plant": {"motr": {}}})") == "plant.motr");
  CHECK(refused(R"({"events": {}})") == "events");
  CHECK(refused(R"({"events": [{"setpoint": 1}]})") == "events[0].t");
  CHECK(refused(R"({"duration": 10, "events": [{"t": 11, "setpoint": 1}]})") == "events[0].t");
  CHECK(refused(R"({"events": [{"t": 1}]})") == "events[0]");
  CHECK(refused(R"({"events": [{"t": 1, "setpoint": 1}, {"t": 2, "prbs": {"amplitude": -1}}]})") == "events[1].prbs.amplitude");
  CHECK(refused(R"({"events": [{"t": 1, "sample_time": 0.01}]})") == "events[0].sample_time");
  CHECK(refused(R"({"events": [{"t": 1, "estimator": {"order": 3}}]})") == "events[0].estimator.order");
  CHECK(refused(R"({"events": [3]})") == "events[0]");
  CHECK(refused(R"({"name": 3})") == "name");
  CHECK(refused(R"([1, 2])") == "");
  // Found by an adversarial session: a setpoint the potentiometer cannot read turned the motor
  // for ever; a dead zone at the voltage limit never moved it; 1e5 substeps a sample for 1e6 s.
  CHECK(refused(R"({"plant": {"sensor_dead_band": 0.1}, "setpoint": 4})") == "setpoint");
  CHECK(refused(R"({"plant": {"preset": "lab-servo"}, "events": [{"t": 1, "setpoint": -3.1}]})") == "events[0].setpoint");
  CHECK(refused(R"({"setpoint": 4, "events": [{"t": 1, "plant": {"sensor_dead_band": 0.1}}]})") ==
        "events[0].plant.sensor_dead_band");
  CHECK(refused(R"({"plant": {"dead_zone": 20}})") == "plant.dead_zone");
  CHECK(refused(R"({"sample_time": 1, "pole_placement": {"wn": 0.5}, "duration": 1e6,
                    "plant": {"backlash": 0.01, "substep": 2e-5}})") == "plant.substep");
  CHECK(refused(R"({"duration": 1e6, "events": [{"t": 1, "plant": {"backlash": 0.01, "substep": 1e-5}}]})") ==
        "events[0].plant.substep");
  CHECK_NOTHROW(parse_experiment(json::parse(R"({"duration": 60, "plant": {"backlash": 0.01, "substep": 1e-5}})")));
  // A later event is validated against the state the earlier ones leave: wn = 50 is fine at
  // Ts = 0.05 (Nyquist 62.8) ...
  CHECK_NOTHROW(parse_experiment(json::parse(R"({"events": [{"t": 1, "pole_placement": {"wn": 50}}]})")));
  // ... but not at Ts = 0.1.
  CHECK(refused(R"({"sample_time": 0.1, "events": [{"t": 1, "pole_placement": {"wn": 50}}]})") ==
        "events[0].pole_placement.wn");
}

TEST_CASE("load_experiment reports a missing file and malformed JSON") {
  try {
    load_experiment("/nonexistent/experiment.json");
    FAIL("no error");
  } catch (const InputError& e) {
    CHECK(std::string(e.what()).find("cannot open") != std::string::npos);
  }
  const auto path = std::filesystem::temp_directory_path() / "selftune_bad_experiment.json";
  std::ofstream(path) << "{\"duration\": 5,";
  try {
    load_experiment(path.string());
    FAIL("no error");
  } catch (const InputError& e) {
    CHECK(std::string(e.what()).find("malformed JSON") != std::string::npos);
  }
  std::filesystem::remove(path);
}

TEST_CASE("every shipped experiment file parses") {
  int count = 0;
  for (const auto& entry : std::filesystem::directory_iterator(std::string(SELFTUNE_SOURCE_DIR) + "/experiments")) {
    if (entry.path().extension() != ".json") continue;
    INFO(entry.path().string());
    CHECK_NOTHROW(load_experiment(entry.path().string()));
    ++count;
  }
  CHECK(count >= 4);
}

TEST_CASE("experiments the fuzzer found: refused cleanly") {
  std::string deep = R"({"extra": )";
  for (int i = 0; i < 50; ++i) deep += '[';
  for (int i = 0; i < 50; ++i) deep += ']';
  deep += "}";
  CHECK(refused(deep) == "");  // too deep: refused before the unknown key is even looked at
  CHECK(refused(R"({"duration": 2, "plant": {"La": 5e-324}, "events": [{"t": 1, "plant": {"Kb": 1e30}}]})") ==
        "plant.motor.La");
  CHECK(refused(R"({"duration": 2, "events": [{"t": 1, "plant": {"Kb": 1e30}}]})") == "events[0].plant.motor.Kb");
}

namespace {

std::string refused_live(const std::string& text, double period_s = 0.05, bool simulator = true) {
  try {
    plan_live_experiment(json::parse(text), period_s, simulator, "experiment.");
  } catch (const InputError& e) {
    return e.field();
  }
  FAIL("accepted " << text);
  return "";
}

}  // namespace

TEST_CASE("a live experiment: settings first, each event at the first sample at or after its t, in time order") {
  const auto live = plan_live_experiment(json::parse(R"({
      "name": "x", "description": "d", "duration": 2, "sample_time": 0.05, "mode": "pd",
      "events": [{"t": 1.01, "setpoint": 2}, {"t": 0, "setpoint": 1}, {"t": 1.0, "setpoint": 3},
                 {"t": 0.049, "pd": {"kp": 2}}, {"t": 1.02, "setpoint": 4}, {"t": 2, "setpoint": 0}]})"),
                                         0.05, true, "experiment.");
  CHECK(live.name == "x");
  CHECK(live.duration == 2.0);
  // The file's settings (without name, description, duration, sample_time), then the t = 0 event.
  REQUIRE(live.start.size() == 2);
  CHECK(live.start[0] == json::parse(R"({"mode": "pd"})"));
  CHECK(live.start[1] == json::parse(R"({"setpoint": 1})"));
  CHECK(live.start_fields == std::vector<std::string>{"experiment.", "experiment.events[1]."});
  REQUIRE(live.events.size() == 5);
  // 0.049 s -> sample 1 (never early); 1.0 -> 20 exactly (not 21 by rounding); 1.01 and 1.02 ->
  // 21 in the order of t; the duration's own sample is the last.
  const std::vector<std::int64_t> offsets = {1, 20, 21, 21, 40};
  const std::vector<std::size_t> indexes = {3, 2, 0, 4, 5};
  for (std::size_t i = 0; i < live.events.size(); ++i) {
    CAPTURE(i);
    CHECK(live.events[i].offset == offsets[i]);
    CHECK(live.events[i].index == indexes[i]);
    CHECK(!live.events[i].command.contains("t"));
  }
}

TEST_CASE("a live experiment refuses what the running server cannot do, naming the field") {
  CHECK(refused_live(R"({"events": []})") == "experiment.duration");
  CHECK(refused_live(R"({"duration": 3601})") == "experiment.duration");
  CHECK(refused_live(R"({"duration": 0.01})") == "experiment.duration");  // shorter than a sample
  CHECK(refused_live(R"({"duration": 5, "sample_time": 0.01})") == "experiment.sample_time");
  CHECK(refused_live(R"({"duration": 5, "plant": {"external": {"command": ["sh"]}}})") == "experiment.plant");
  CHECK(refused_live(R"({"duration": 5, "events": [{"t": 1, "clear_fault": true}]})") == "experiment.events[0].clear_fault");
  CHECK(refused_live(R"({"duration": 5, "events": [{"t": 6, "setpoint": 1}]})") == "experiment.events[0].t");
  CHECK(refused_live(R"({"duration": 5, "events": [{"setpoint": 1}]})") == "experiment.events[0].t");
  CHECK(refused_live(R"({"duration": 5, "events": {}})") == "experiment.events");
  CHECK(refused_live(R"({"duration": 5, "name": 1})") == "experiment.name");
  CHECK(refused_live(R"([1])") == "experiment");
  // Nothing but a duration: a run that changes nothing at its start, as a "record" run.
  CHECK(plan_live_experiment(json::parse(R"({"duration": 5})"), 0.05, true, "").start.empty());
  // On hardware the simulator's plant settings cannot apply, at the top or in an event.
  CHECK(refused_live(R"({"duration": 5, "plant": {"preset": "lab-servo"}})", 0.05, false) == "experiment.plant");
  CHECK(refused_live(R"({"duration": 5, "events": [{"t": 1, "plant": {"load_torque": 0.1}}]})", 0.05, false) ==
        "experiment.events[0].plant");
  CHECK_NOTHROW(plan_live_experiment(json::parse(R"({"duration": 5, "plant": {"preset": "lab-servo"}})"), 0.05, true, ""));
  json many = {{"duration", 5}, {"events", json::array()}};
  for (std::size_t i = 0; i <= LiveExperiment::kMaxEvents; ++i) many["events"].push_back({{"t", 1}, {"setpoint", 1}});
  CHECK(refused_live(many.dump()) == "experiment.events");
}
