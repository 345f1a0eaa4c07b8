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
