// A first run on a rig: the commissioning check through the API, and what `serve --driver
// comedi` refuses before it touches a board.
#include <doctest/doctest.h>

#include <fstream>

#include "server_process.hpp"

using namespace selftune::testing;
using nlohmann::json;

namespace {

json wait_for_check(httplib::Client& c, double seconds) {
  return wait_for_state(c, [](const json& s) {
    const json& k = s["commissioning"];
    return !k["running"].get<bool>() && k["last"].is_object();
  }, seconds);
}

std::string write_config(const std::string& dir, const json& config) {
  const std::string path = dir + "/config.json";
  std::ofstream(path) << config.dump(2);
  return path;
}

}  // namespace

TEST_CASE("the commissioning check through the API: passes on the simulator, result stored beside the logs") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--max-overruns", "1000000"});
  auto c = server.client();
  // It runs in mode off only.
  auto res = c->Post("/api/commands", R"({"commission": {}})", "application/json");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["field"] == "commission");
  res = c->Post("/api/commands", R"({"mode": "off", "commission": {"max_v": 2, "ramp_v_per_s": 2}})", "application/json");
  REQUIRE(res->status == 200);
  const json running = wait_for_state(*c, [](const json& s) { return s["commissioning"]["running"] == true; }, 2);
  CHECK(running["commissioning"]["running"] == true);
  const json state = wait_for_check(*c, 10);
  const json& result = state["commissioning"]["last"]["result"];
  MESSAGE("commissioning on the simulator: " << result.dump());
  CHECK(result["verdict"] == "passed");
  CHECK(result["breakaway_pos_v"].get<double>() > 0);
  CHECK(result["breakaway_neg_v"].get<double>() < 0);
  CHECK(state["commissioning"]["passed"] == true);
  CHECK(state["commissioning"]["required"] == false);
  CHECK(state["sample"]["u"] == 0.0);
  const json stored = json::parse(read_file(server.log_dir() + "/commissioning.json"));
  CHECK(stored["result"] == result);
  CHECK(stored["fingerprint"] == state["commissioning"]["fingerprint"]);
  // The simulator does not require it: PD was never refused.
  CHECK(c->Post("/api/commands", R"({"mode": "pd"})", "application/json")->status == 200);
}

TEST_CASE("the commissioning check fails a dead sensor") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--max-overruns", "1000000"});
  auto c = server.client();
  REQUIRE(c->Post("/api/commands", R"({"mode": "off", "inject": {"sensor": "stuck"}, "commission": {}})",
                  "application/json")->status == 200);
  json state = wait_for_check(*c, 15);
  CHECK(state["commissioning"]["last"]["result"]["verdict"] == "dead_sensor");
  CHECK(state["commissioning"]["passed"] == false);
}

TEST_CASE("a STOP ends a running commissioning check at once") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--max-overruns", "1000000"});
  auto c = server.client();
  REQUIRE(c->Post("/api/commands", R"({"mode": "off", "commission": {}})", "application/json")->status == 200);
  // Into the first push, then STOP.
  REQUIRE(wait_for_state(*c, [](const json& s) { return s["sample"]["u"].get<double>() > 0.05; }, 5)["sample"]["u"] > 0.05);
  REQUIRE(c->Post("/api/commands", R"({"mode": "off"})", "application/json")->status == 200);
  json state = get_json(*c, "/api/state");
  CHECK(state["sample"]["u"] == 0.0);
  state = wait_for_check(*c, 2);
  CHECK(state["commissioning"]["last"]["result"]["verdict"] == "aborted");
}

TEST_CASE("serve --driver comedi refuses to start without soft limits, a rate limit and a voltage limit") {
  const std::string dir = make_temp_dir("selftune-rig");
  const json device = {{"device", "/dev/selftune-no-such-board"}, {"sensor_gain", 0.6283}};
  // Nothing named: every missing setting is listed.
  std::string config = write_config(dir, {{"comedi", device}});
  auto [status, out] = run_selftune("serve --driver comedi --port 0 --no-realtime --config " + config);
  MESSAGE(out);
  CHECK(status == 2);
  for (const char* key : {"safety.position_min", "safety.position_max", "safety.max_rate", "voltage_limit"}) {
    CHECK(out.find(key) != std::string::npos);
  }
  config = write_config(dir, {{"comedi", device},
                              {"voltage_limit", 3},
                              {"safety", {{"position_min", -1}, {"position_max", 1}, {"max_rate", 0}}}});
  std::tie(status, out) = run_selftune("serve --driver comedi --port 0 --no-realtime --config " + config);
  CHECK(status == 2);
  CHECK(out.find("max_rate must be > 0") != std::string::npos);
  // Everything named: it gets as far as the device.
  config = write_config(dir, {{"comedi", device},
                              {"mode", "pd"},
                              {"voltage_limit", 3},
                              {"safety", {{"position_min", -1}, {"position_max", 1}, {"max_rate", 20}}}});
  std::tie(status, out) = run_selftune("serve --driver comedi --port 0 --no-realtime --config " + config);
  CHECK(status == 2);
  CHECK(out.find("cannot open /dev/selftune-no-such-board") != std::string::npos);
  CHECK(out.find("mode pd from --config waits") != std::string::npos);
}

// ---- The whole server against the fake PCI-6251 (tests/drivers/fake_comedi.hpp) ----

namespace {

/// A rig config for selftune-fakeboard: the fake's defaults are a 3 V/rad potentiometer and a
/// 2.5 V/V amplifier, so the driver's gains are their inverse and the amplifier's gain.
json fake_rig_config(double sensor_gain = 1.0 / 3.0) {
  return {{"comedi", {{"device", "/dev/comedi0"}, {"sensor_gain", sensor_gain}, {"actuator_gain", 2.5},
                      {"output_limit", 4.0}, {"ai", {{"aref", "diff"}}}}},
          {"voltage_limit", 6},
          {"mode", "pd"},
          {"safety", {{"position_min", -2.5}, {"position_max", 2.5}, {"max_rate", 40}}}};
}

struct FakeRig {
  std::string dir = make_temp_dir("selftune-fakerig");
  std::string config;
  std::unique_ptr<ServerProcess> server;

  explicit FakeRig(const std::string& faults = "", const json& rig = fake_rig_config(), std::string log_dir = "") {
    config = dir + "/rig.json";
    std::ofstream(config) << rig.dump(2);
    const std::string spec = "SELFTUNE_FAKE_COMEDI=calibration_file=" + dir + "/cal,write_calibration=1,period=0.01" +
                             (faults.empty() ? "" : "," + faults);
    server = std::make_unique<ServerProcess>(SELFTUNE_FAKEBOARD_BINARY, std::vector<std::string>{spec},
                                             std::vector<std::string>{"--driver", "comedi", "--config", config,
                                                                      "--period", "0.01", "--no-realtime"},
                                             std::move(log_dir));
  }
};

/// Runs the commissioning check; returns the verdict.
std::string commission(ServerProcess& server) {
  auto c = server.client();
  REQUIRE(c->Post("/api/commands", R"({"mode": "off", "commission": {}})", "application/json")->status == 200);
  const json state = wait_for_check(*c, 20);
  return state["commissioning"]["last"]["result"]["verdict"];
}

}  // namespace

TEST_CASE("the fake board: a rig starts in off, refuses PD until commissioned, then runs and records") {
  FakeRig rig;
  ServerProcess& server = *rig.server;
  auto c = server.client();
  const json health = get_json(*c, "/api/health");
  MESSAGE("fake board: " << health["driver_description"]);
  CHECK(health["driver_description"].get<std::string>().find("pci-6251") != std::string::npos);
  CHECK(health["driver_description"].get<std::string>().find("calibration file " + rig.dir + "/cal") != std::string::npos);
  json state = get_json(*c, "/api/state");
  CHECK(state["settings"]["mode"] == "off");  // the config said pd
  CHECK(state["commissioning"]["required"] == true);
  auto res = c->Post("/api/commands", R"({"mode": "pd"})", "application/json");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["error"].get<std::string>().find("commissioning check") != std::string::npos);

  const std::string verdict = commission(server);
  state = get_json(*c, "/api/state");
  MESSAGE("commissioning on a healthy fake rig: " << state["commissioning"]["last"]["result"].dump());
  REQUIRE(verdict == "passed");
  // The fake's 0.2 V of static friction, seen through the 2.5 V/V amplifier's input.
  const double breakaway = state["commissioning"]["last"]["result"]["breakaway_pos_v"];
  CHECK(breakaway > 0.2);
  CHECK(breakaway < 0.6);

  // Unlocked: PD holds a setpoint; a step run records its log; STOP latches.
  REQUIRE(c->Post("/api/commands", R"({"mode": "pd", "setpoint": 0.5, "pd": {"kp": 3, "kd": 1.5}})", "application/json")->status == 200);
  res = c->Post("/api/runs", R"({"kind": "step", "to": 1.0, "duration": 3})", "application/json");
  REQUIRE(res->status == 201);
  const int id = json::parse(res->body)["id"];
  json run;
  for (int i = 0; i < 100; ++i) {
    run = get_json(*c, "/api/runs/" + std::to_string(id));
    if (run["state"] == "done") break;
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  REQUIRE(run["state"] == "done");
  const auto rows = csv_rows(c->Get("/api/runs/" + std::to_string(id) + "/log.csv")->body);
  CHECK(rows.size() == 300);
  MESSAGE("a step on the fake rig under PD: " << run["summary"]["step"].dump());
  CHECK(std::abs(run["summary"]["step"]["steady_state_error"].get<double>()) < 0.2);  // PD against friction
  REQUIRE(c->Post("/api/stop")->status == 200);
  CHECK(get_json(*c, "/api/state")["stopped"]["by"] == "api");

  // The result is kept beside the logs: a restart on the same rig is not asked again...
  const std::string logs = server.log_dir();
  rig.server.reset();
  FakeRig again("", fake_rig_config(), logs);
  auto c2 = again.server->client();
  CHECK(get_json(*c2, "/api/state")["commissioning"]["passed"] == true);
  CHECK(c2->Post("/api/commands", R"({"mode": "pd"})", "application/json")->status == 200);
  // ... until its wiring settings change.
  again.server.reset();
  FakeRig rewired("", fake_rig_config(0.3), logs);
  auto c3 = rewired.server->client();
  CHECK(get_json(*c3, "/api/state")["commissioning"]["passed"] == false);
  CHECK(c3->Post("/api/commands", R"({"mode": "pd"})", "application/json")->status == 400);
}

TEST_CASE("the fake board: the config's limits are ceilings, and an experiment runs on the rig as a recorded run") {
  FakeRig rig;
  auto c = rig.server->client();
  // Tightened: yes. Loosened, by a command or an experiment: refused, naming the field, nothing changed.
  const std::vector<std::pair<std::string, std::string>> loosen = {
      {R"({"voltage_limit": 6.5})", "voltage_limit"},
      {R"({"safety": {"position_min": -3}})", "safety.position_min"},
      {R"({"safety": {"position_max": 2.6}})", "safety.position_max"},
      {R"({"safety": {"max_rate": 0}})", "safety.max_rate"},
      {R"({"safety": {"max_rate": 41}})", "safety.max_rate"},
      {R"({"safety": {"runaway_after": 0}})", "safety.runaway_after"},  // 0 turns the check off
      {R"({"supervisor": {"gain_sign": -1}, "pd": {"kp": -3, "kd": -1.5}})", "supervisor.gain_sign"},  // not the commissioned sign
  };
  for (const auto& [body, field] : loosen) {
    CAPTURE(body);
    auto res = c->Post("/api/commands", body, "application/json");
    CHECK(res->status == 400);
    CHECK(json::parse(res->body)["field"] == field);
    // In an experiment, even loosened only for a while: each event is checked, named as in the file.
    res = c->Post("/api/runs", R"({"kind": "experiment", "experiment": {"duration": 1, "events": [{"t": 0.5, )" +
                                   body.substr(1) + R"(, {"t": 0.8, "voltage_limit": 5, "safety": {"position_min": -2,
                                   "position_max": 2, "max_rate": 30, "runaway_after": 0.2}, "supervisor": {"gain_sign": 1}}]}})",
                  "application/json");
    CHECK(res->status == 400);
    CHECK(json::parse(res->body)["field"] == "experiment.events[0]." + field);
  }
  CHECK(get_json(*c, "/api/config")["voltage_limit"] == 6.0);
  REQUIRE(c->Post("/api/commands", R"({"voltage_limit": 5, "safety": {"position_min": -2, "position_max": 2, "max_rate": 30}})",
                  "application/json")->status == 200);
  CHECK(c->Post("/api/commands", R"({"voltage_limit": 6})", "application/json")->status == 200);  // back up to the ceiling
  // The simulator's plant settings do not apply to a rig; modes wait for the commissioning check.
  auto res = c->Post("/api/runs", R"({"kind": "experiment", "experiment": {"duration": 1, "plant": {"preset": "lab-servo"}}})",
                     "application/json");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["field"] == "experiment.plant");
  res = c->Post("/api/runs", R"({"kind": "experiment", "experiment": {"duration": 1, "events": [{"t": 0.2, "mode": "pd"}]}})",
                "application/json");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["error"].get<std::string>().find("commissioning check") != std::string::npos);
  REQUIRE(commission(*rig.server) == "passed");
  res = c->Post("/api/runs", R"({"kind": "experiment", "experiment": {"duration": 1.5, "mode": "pd", "pd": {"kp": 3, "kd": 1.5},
                  "events": [{"t": 0.1, "setpoint": 0.5}, {"t": 1.5, "mode": "off"}]}})", "application/json");
  REQUIRE(res->status == 201);
  const int id = json::parse(res->body)["id"];
  res = c->Get("/api/runs/" + std::to_string(id) + "?wait=10");
  const json run = json::parse(res->body);
  REQUIRE(run["state"] == "done");
  CHECK(run["summary"]["events"][1]["applied_t"] == doctest::Approx(1.5));
  CHECK(std::abs(run["summary"]["final_sample"]["y"].get<double>() - 0.5) < 0.2);  // PD against the fake's friction
  CHECK(get_json(*c, "/api/config")["mode"] == "off");  // the file's last event
}

TEST_CASE("the fake board: the commissioning check fails a reversed sensor, a dead sensor and a disconnected amplifier") {
  for (const auto& [faults, expected] : std::vector<std::pair<std::string, std::string>>{
           {"reversed_sensor=1", "reversed"}, {"dead_sensor=1", "dead_sensor"}, {"amplifier_disconnected=1", "no_motion"}}) {
    FakeRig rig(faults);
    const std::string verdict = commission(*rig.server);
    auto c = rig.server->client();
    const json state = get_json(*c, "/api/state");
    MESSAGE("commissioning with " << faults << ": " << verdict << " " << state["commissioning"]["last"]["result"].dump());
    CHECK(verdict == expected);
    CHECK(state["commissioning"]["passed"] == false);
    CHECK(state["sample"]["u"] == 0.0);
    CHECK(c->Post("/api/commands", R"({"mode": "pd"})", "application/json")->status == 400);
  }
}

TEST_CASE("the fake board: a read error is a fault with its errno, at 0 V") {
  FakeRig rig("read_error=ETIME,read_error_after=300");
  auto c = rig.server->client();
  const json state = wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "fault"; }, 10);
  MESSAGE("a failing read on the fake board: " << state["status"]["fault"].dump());
  REQUIRE(state["status"]["health"] == "fault");
  CHECK(state["status"]["fault"]["reason"] == "sensor_read");
  CHECK(state["status"]["fault"]["errno"] == "ETIME");
  CHECK(state["sample"]["u"] == 0.0);
}
