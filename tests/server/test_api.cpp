// Headless API tests: a real `selftune serve` process on a real port, driven over HTTP.
#include <doctest/doctest.h>

#include <sched.h>
#include <sys/resource.h>

#include <atomic>
#include <fstream>
#include <map>
#include <set>
#include <sstream>

#include "server_process.hpp"

using namespace selftune::testing;
using nlohmann::json;

namespace {

httplib::Result post(httplib::Client& c, const std::string& path, const std::string& body) {
  return c.Post(path, body, "application/json");
}

json wait_for_run(httplib::Client& c, int id, double seconds) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  json run;
  while (std::chrono::steady_clock::now() < deadline) {
    run = get_json(c, "/api/runs/" + std::to_string(id));
    if (run["state"] != "pending" && run["state"] != "recording") break;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return run;
}

struct Csv {
  std::vector<std::string> comments;
  std::vector<std::string> header;
  std::vector<std::vector<std::string>> rows;
};

Csv parse_csv(const std::string& text) {
  Csv csv;
  std::istringstream in(text);
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind("#", 0) == 0) {
      csv.comments.push_back(line);
      continue;
    }
    std::vector<std::string> fields;
    std::stringstream ls(line);
    for (std::string f; std::getline(ls, f, ',');) fields.push_back(f);
    if (csv.header.empty()) csv.header = fields;
    else csv.rows.push_back(fields);
  }
  return csv;
}

std::size_t column(const Csv& csv, const std::string& name) {
  for (std::size_t i = 0; i < csv.header.size(); ++i) {
    if (csv.header[i] == name) return i;
  }
  FAIL("no column " << name);
  return 0;
}

}  // namespace

TEST_CASE("health, state, config, metrics and the dashboard are served") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  const json health = get_json(*c, "/api/health");
  CHECK(health["ok"] == true);
  CHECK(health["driver"] == "sim");
  CHECK(health["loop_running"] == true);

  const json state = get_json(*c, "/api/state");
  for (const char* key : {"sample", "status", "settings", "loop", "driver", "poles", "true_parameters"}) {
    CHECK_MESSAGE(state.contains(key), key);
  }
  CHECK(state["loop"]["period_s"] == 0.01);
  CHECK(state["loop"]["late_samples"].get<std::uint64_t>() <= state["loop"]["overruns"].get<std::uint64_t>());
  CHECK(state["loop"]["cpu"].is_null());  // --no-realtime and no --rt-cpu: not pinned
  CHECK(state["status"]["mode"] == "pd");
  CHECK(state["status"]["health"] == "running");
  CHECK(state["true_parameters"]["b1"].get<double>() > 0);
  CHECK(state["poles"]["desired_poles"].size() == 2);
  CHECK(state["poles"]["observer_poles"] == json::parse("[[0.0, 0.0], [0.0, 0.0]]"));  // the paper: at the origin
  CHECK(state["status"]["design"].is_string());

  const json config = get_json(*c, "/api/config");
  CHECK(config["sample_time"] == 0.01);
  CHECK(config["estimator"]["lambda"] == 0.95);
  CHECK(config["plant"]["motor"]["Jm"] == 0.0019);

  auto metrics = c->Get("/metrics");
  REQUIRE(metrics);
  CHECK(metrics->status == 200);
  for (const char* name : {"selftune_loop_period_seconds 0.01", "selftune_loop_jitter_seconds{quantile=\"0.5\"}",
                           "selftune_loop_jitter_seconds{quantile=\"0.99\"}", "selftune_loop_jitter_seconds{quantile=\"1\"}",
                           "selftune_loop_overruns_total", "selftune_loop_late_samples_total",
                           "selftune_loop_compute_seconds", "selftune_stream_clients", "selftune_samples_total"}) {
    CHECK_MESSAGE(metrics->body.find(name) != std::string::npos, name);
  }

  auto page = c->Get("/");
  REQUIRE(page);
  CHECK(page->status == 200);
  CHECK(page->get_header_value("Content-Type").find("text/html") == 0);
  CHECK(page->body.find("SelfTune") != std::string::npos);
}

TEST_CASE("a command is applied at a sample boundary and the loop follows it") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  auto res = post(*c, "/api/commands", R"({"setpoint": 1.0})");
  REQUIRE(res);
  REQUIRE(res->status == 200);
  const json answer = json::parse(res->body);
  CHECK(answer["applied"] == true);
  CHECK(answer["settings"]["setpoint"] == 1.0);
  const json state = wait_for_state(*c, [](const json& s) { return std::abs(s["sample"]["y"].get<double>() - 1.0) < 0.01; }, 5.0);
  CHECK(state["sample"]["r"] == 1.0);
  CHECK(std::abs(state["sample"]["y"].get<double>() - 1.0) < 0.01);
  CHECK(state["applied_seq"].get<int>() >= answer["seq"].get<int>());

  // An array is applied whole, in order, at one sample.
  res = post(*c, "/api/commands", R"([{"mode": "off"}, {"setpoint": 0.5}, {"pd": {"kp": 1.0}}])");
  REQUIRE(res->status == 200);
  const json s = get_json(*c, "/api/state");
  CHECK(s["status"]["mode"] == "off");
  CHECK(s["settings"]["setpoint"] == 0.5);
  CHECK(s["settings"]["pd"]["kp"] == 1.0);
  CHECK(s["sample"]["u"] == 0.0);  // off: 0 V
}

TEST_CASE("PATCH /api/config changes settings and refuses what needs a restart") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  auto res = c->Patch("/api/config", R"({"pole_placement": {"zeta": 0.8, "form": "2dof"}, "plant": {"noise_std": 0.001}})",
                      "application/json");
  REQUIRE(res);
  REQUIRE(res->status == 200);
  json config = get_json(*c, "/api/config");
  CHECK(config["pole_placement"]["zeta"] == 0.8);
  CHECK(config["pole_placement"]["form"] == "2dof");
  CHECK(config["plant"]["noise_std"] == 0.001);
  for (const char* body : {R"({"sample_time": 0.02})", R"({"estimator": {"order": 3}})", R"({"reset_estimator": true})"}) {
    res = c->Patch("/api/config", body, "application/json");
    REQUIRE(res);
    CHECK_MESSAGE(res->status == 400, body);
  }
  CHECK(get_json(*c, "/api/config") == config);
}

TEST_CASE("bad input gets a clear 4xx naming the field and changes nothing") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  const json before = get_json(*c, "/api/config");
  struct Case {
    std::string method, path, body;
    int status;
    std::string field;
  };
  const std::vector<Case> cases = {
      {"POST", "/api/commands", "{not json", 400, ""},
      {"POST", "/api/commands", "", 400, ""},
      {"POST", "/api/commands", "[]", 400, ""},
      {"POST", "/api/commands", "{}", 400, ""},
      {"POST", "/api/commands", "42", 400, ""},
      {"POST", "/api/commands", R"({"estimator": {"lambda": 2}})", 400, "estimator.lambda"},
      {"POST", "/api/commands", R"({"estimator": {"lambda": "0.9"}})", 400, "estimator.lambda"},
      {"POST", "/api/commands", R"({"estimator": {"delta": 0}})", 400, "estimator.delta"},
      {"POST", "/api/commands", R"({"setpoint": 1e300})", 400, "setpoint"},
      {"POST", "/api/commands", R"({"setpoint": 1e400})", 400, ""},
      {"POST", "/api/commands", R"({"setpoint": null})", 400, "setpoint"},
      {"POST", "/api/commands", R"({"setpoint": 1, "sepoint": 2})", 400, "sepoint"},
      {"POST", "/api/commands", R"({"mode": "turbo"})", 400, "mode"},
      {"POST", "/api/commands", R"({"prbs": {"amplitude": -1}})", 400, "prbs.amplitude"},
      {"POST", "/api/commands", R"({"prbs": {"bits": 30}})", 400, "prbs.bits"},
      {"POST", "/api/commands", R"({"pd": {"alpha": 1.5}})", 400, "pd.alpha"},
      {"POST", "/api/commands", R"({"pole_placement": {"wn": 1000}})", 400, "pole_placement.wn"},
      {"POST", "/api/commands", R"({"pole_placement": {"zeta": -1}})", 400, "pole_placement.zeta"},
      {"POST", "/api/commands", R"({"voltage_limit": -5})", 400, "voltage_limit"},
      {"POST", "/api/commands", R"({"plant": {"Jm": -1}})", 400, "plant.motor.Jm"},
      {"POST", "/api/commands", R"({"clear_fault": "yes"})", 400, "clear_fault"},
      {"POST", "/api/commands", R"([{"setpoint": 2}, {"pd": {"kp": "x"}}])", 400, "[1].pd.kp"},
      // A setpoint the potentiometer cannot read, and a dead zone the voltage never gets past.
      {"POST", "/api/commands", R"([{"plant": {"sensor_dead_band": 0.2}}, {"setpoint": 4}])", 400, "[1].setpoint"},
      {"POST", "/api/commands", R"({"plant": {"dead_zone": 20}})", 400, "plant.dead_zone"},
      {"PATCH", "/api/config", R"({"supervisor": {"gain_sign": 2}})", 400, "supervisor.gain_sign"},
      {"PATCH", "/api/config", R"([1])", 400, ""},
      {"POST", "/api/runs", R"({"kind": "sine"})", 400, "kind"},
      {"POST", "/api/runs", R"({"kind": "step"})", 400, "to"},
      {"POST", "/api/runs", R"({"kind": "step", "to": 1, "duration": -3})", 400, "duration"},
      {"POST", "/api/runs", R"({"kind": "step", "to": 1, "color": "red"})", 400, "color"},
      {"POST", "/api/runs", R"({"kind": "prbs", "amplitude": -1})", 400, "amplitude"},
  };
  for (const auto& t : cases) {
    httplib::Result res = t.method == "POST" ? post(*c, t.path, t.body) : c->Patch(t.path, t.body, "application/json");
    REQUIRE(res);
    INFO(t.method << " " << t.path << " " << t.body << " -> " << res->status << " " << res->body);
    CHECK(res->status == t.status);
    const json error = json::parse(res->body);
    CHECK(error.contains("error"));
    CHECK_FALSE(error["error"].get<std::string>().empty());
    CHECK(error["field"] == t.field);
  }
  CHECK(get_json(*c, "/api/config") == before);
  CHECK(get_json(*c, "/api/runs").empty());
}

TEST_CASE("wrong methods, unknown endpoints, bad run ids and huge bodies") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  auto res = c->Get("/api/commands");
  REQUIRE(res);
  CHECK(res->status == 405);
  CHECK(res->get_header_value("Allow") == "POST");
  res = c->Delete("/api/state");
  CHECK(res->status == 405);
  res = c->Get("/api/nothing");
  CHECK(res->status == 404);
  CHECK(json::parse(res->body).contains("error"));
  for (const char* path : {"/api/runs/999", "/api/runs/999/log.csv", "/api/runs/abc", "/api/runs/1/../../etc/passwd",
                           "/api/runs/%2e%2e/log.csv"}) {
    res = c->Get(path);
    REQUIRE(res);
    CHECK_MESSAGE(res->status == 404, path);
  }
  for (const char* path : {"/../../../../etc/passwd", "/..%2f..%2f..%2fetc/passwd", "/%2e%2e/%2e%2e/etc/passwd"}) {
    res = c->Get(path);
    REQUIRE(res);
    CHECK_MESSAGE((res->status == 400 || res->status == 404), path << " -> " << res->status);
    CHECK(res->body.find("root:") == std::string::npos);
  }
  const std::string huge = "{\"setpoint\": 1, \"pad\": \"" + std::string(200000, 'x') + "\"}";
  res = post(*c, "/api/commands", huge);
  REQUIRE(res);
  CHECK(res->status == 413);
  CHECK(get_json(*c, "/api/config")["setpoint"] == 0.0);
}

TEST_CASE("the stream delivers every sample in order, in batches at about 20 Hz") {
  ServerProcess server({"--period", "0.005", "--no-realtime"});
  auto c = server.client();
  std::string buffer;
  const auto start = std::chrono::steady_clock::now();
  const double seconds = 3.0;
  c->Get("/api/stream", [&](const char* data, std::size_t length) {
    buffer.append(data, length);
    return std::chrono::steady_clock::now() - start < std::chrono::duration<double>(seconds);
  });
  int batches = 0, statuses = 0;
  std::int64_t expected_n = -1, samples = 0;
  std::size_t pos = 0;
  while (true) {
    const std::size_t end = buffer.find("\n\n", pos);
    if (end == std::string::npos) break;
    const std::string event = buffer.substr(pos, end - pos);
    pos = end + 2;
    const auto data_at = event.find("data: ");
    if (data_at == std::string::npos) continue;
    const json data = json::parse(event.substr(data_at + 6));
    if (event.find("event: status") != std::string::npos) {
      ++statuses;
      CHECK(data.contains("status"));
      continue;
    }
    REQUIRE(event.find("event: samples") != std::string::npos);
    ++batches;
    const std::int64_t n0 = data["n0"].get<std::int64_t>();
    const auto count = data["count"].get<std::int64_t>();
    if (expected_n >= 0) REQUIRE_MESSAGE(n0 == expected_n, "a gap or reordering in the stream");
    expected_n = n0 + count;
    samples += count;
    CHECK(data["t"].size() == static_cast<std::size_t>(count));
    CHECK(data["y"].size() == static_cast<std::size_t>(count));
    CHECK(data["b1"].size() == static_cast<std::size_t>(count));
    CHECK(data["b1_std"].size() == static_cast<std::size_t>(count));
    CHECK(data["wall_ms"].size() == static_cast<std::size_t>(count));
  }
  CHECK(statuses >= 1);  // the first event is the current state
  // 20 Hz for 3 s, with slack for a shared machine.
  CHECK(batches >= 40);
  CHECK(batches <= 70);
  // Every sample of 200 Hz arrives: about 600 in 3 s, none missing (checked above).
  CHECK(samples >= 500);
}

namespace {

/// The events of an SSE text: (type, data).
std::vector<std::pair<std::string, json>> sse_events(const std::string& buffer) {
  std::vector<std::pair<std::string, json>> out;
  std::size_t pos = 0;
  for (;;) {
    const std::size_t end = buffer.find("\n\n", pos);
    if (end == std::string::npos) break;
    const std::string event = buffer.substr(pos, end - pos);
    pos = end + 2;
    const auto type_at = event.find("event: ");
    const auto data_at = event.find("data: ");
    if (type_at == std::string::npos || data_at == std::string::npos) continue;
    const auto type_end = event.find('\n', type_at);
    out.emplace_back(event.substr(type_at + 7, type_end - type_at - 7), json::parse(event.substr(data_at + 6)));
  }
  return out;
}

std::string read_stream(httplib::Client& c, const std::string& path, double seconds) {
  std::string buffer;
  const auto start = std::chrono::steady_clock::now();
  c.Get(path, [&](const char* data, std::size_t length) {
    buffer.append(data, length);
    return std::chrono::steady_clock::now() - start < std::chrono::duration<double>(seconds);
  });
  return buffer;
}

}  // namespace

TEST_CASE("a stream client that asks for the history gets every sample since the start, then the live ones, no gap") {
  ServerProcess server({"--period", "0.002", "--no-realtime"});
  auto c = server.client();
  std::this_thread::sleep_for(std::chrono::milliseconds(2500));
  std::map<std::int64_t, double> first_y;  // n -> y, from the first client
  for (int client = 0; client < 2; ++client) {
    const auto events = sse_events(read_stream(*c, "/api/stream?history=1", 1.5));
    REQUIRE(events.size() > 3);
    CHECK(events[0].first == "status");
    std::size_t i = 1;
    std::int64_t n = -1, history_rows = 0;
    for (; i < events.size() && events[i].first == "history"; ++i) {
      const json& block = events[i].second;
      REQUIRE(block["level"] == "raw");  // 2.5 s at 500 Hz: the raw level reaches back to the start
      const auto n0 = block["n0"].get<std::int64_t>();
      if (n < 0) CHECK(n0 <= 1);
      else REQUIRE_MESSAGE(n0 == n, "a gap inside the history");
      const auto count = block["count"].get<std::int64_t>();
      for (std::int64_t k = 0; k < count; ++k) {
        const double y = block["y"][k].get<double>();
        if (client == 0) first_y[n0 + k] = y;
        else if (first_y.count(n0 + k)) CHECK(first_y[n0 + k] == y);  // both tabs draw the same
      }
      n = n0 + count;
      history_rows += count;
    }
    REQUIRE(i < events.size());
    REQUIRE(events[i].first == "history_end");
    CHECK(events[i].second["next_n"] == n);
    CHECK(history_rows > 1000);
    std::int64_t live = 0;
    for (++i; i < events.size(); ++i) {
      if (events[i].first != "samples") continue;
      const json& batch = events[i].second;
      const auto n0 = batch["n0"].get<std::int64_t>();
      const auto count = batch["count"].get<std::int64_t>();
      if (n0 + count <= n) continue;  // already in the history: the seam may overlap ...
      REQUIRE_MESSAGE(n0 <= n, "a gap at the seam");  // ... but never leave a gap
      live += n0 + count - n;
      n = n0 + count;
    }
    CHECK(live > 300);
  }
  // Without the parameter, no history; a bad value is refused.
  const auto plain = sse_events(read_stream(*c, "/api/stream", 0.5));
  for (const auto& [type, data] : plain) CHECK(type != "history");
  for (const char* query : {"history=yes", "history=%00", "history=1%00", "history=%", "history=", "history",
                            "history=1&history=0", "x=1&history=2"}) {
    CAPTURE(query);
    auto res = c->Get(std::string("/api/stream?") + query);
    REQUIRE(res);
    CHECK(res->status == 400);
    CHECK(json::parse(res->body)["field"] == "history");
  }
}

TEST_CASE("--fast-forward runs the first seconds in virtual time, then the loop keeps the wall clock") {
  const auto started = std::chrono::steady_clock::now();
  ServerProcess server({"--period", "0.01", "--no-realtime", "--fast-forward", "60"});
  auto c = server.client();
  const json at = wait_for_state(*c, [](const json& s) { return s["sample"].is_object() && s["sample"]["t"] >= 60.0; }, 20.0);
  const double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count();
  CHECK(wall < 20.0);
  CHECK(at["status"]["health"] == "running");  // no overrun counted while fast
  CHECK(at["loop"]["overruns"] == 0);
  CHECK(at["loop"]["dropped_records"] == 0);  // the loop waited for the publisher
  // From now on, real time: 1 s of wall clock is about 1 s of loop time.
  const double t0 = at["sample"]["t"].get<double>();
  std::this_thread::sleep_for(std::chrono::seconds(1));
  const double t1 = get_json(*c, "/api/state")["sample"]["t"].get<double>();
  CHECK(t1 - t0 > 0.7);
  CHECK(t1 - t0 < 1.5);
  // The virtual minute is history: every sample of it, from the first.
  const auto events = sse_events(read_stream(*c, "/api/stream?history=1", 0.3));
  std::int64_t rows = 0, first = -1;
  for (const auto& [type, data] : events) {
    if (type != "history") continue;
    if (first < 0) first = data["n0"].get<std::int64_t>();
    rows += data["count"].get<std::int64_t>();
  }
  CHECK(first <= 1);
  CHECK(rows >= 6000);
}

TEST_CASE("a step run under pole placement carries the designed step response, and the motor follows it") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  // Identify under the PD, then pole placement (2dof: the response has the design's poles only).
  REQUIRE(post(*c, "/api/commands",
               R"([{"identification": true, "prbs": {"enabled": true, "amplitude": 0.5}, "mode": "pd"},
                   {"pole_placement": {"zeta": 0.9, "wn": 4, "form": "2dof"}}])")->status == 200);
  wait_for_state(*c, [](const json& s) { return s["status"]["converged"] == true; }, 30.0);
  REQUIRE(post(*c, "/api/commands", R"({"prbs": {"enabled": false}, "identification": false, "mode": "adaptive"})")->status == 200);
  std::this_thread::sleep_for(std::chrono::seconds(3));
  auto res = post(*c, "/api/runs", R"({"kind": "step", "to": 1.0, "duration": 3})");
  REQUIRE(res->status == 201);
  const json run = wait_for_run(*c, json::parse(res->body)["id"].get<int>(), 15.0);
  REQUIRE(run["state"] == "done");
  const json& designed = run["summary"]["designed_step"];
  REQUIRE(designed["y"].is_array());
  CHECK(designed["y"].size() == 300);
  CHECK(designed["form"] == "2dof");
  CHECK(std::abs(designed["y"].back().get<double>() - 1.0) < 1e-3);
  // The measured step, normalized to its size, against the design: the simulated motor is the
  // third-order one, the model second order, so a little apart, never far.
  res = c->Get("/api/runs/" + std::to_string(run["id"].get<int>()) + "/log.csv");
  const Csv csv = parse_csv(res->body);
  const double from = run["summary"]["step"]["from"].get<double>(), to = 1.0;
  double worst = 0.0;
  for (std::size_t i = 0; i < csv.rows.size() && i < designed["y"].size(); ++i) {
    const double y = (std::stod(csv.rows[i][column(csv, "y")]) - from) / (to - from);
    worst = std::max(worst, std::abs(y - designed["y"][i].get<double>()));
  }
  MESSAGE("largest gap between measured and designed step: ", worst);
  CHECK(worst < 0.01);  // measured 0.0019
  // Under the PD there is no design to compare with, and the summary says why.
  REQUIRE(post(*c, "/api/commands", R"({"mode": "pd"})")->status == 200);
  res = post(*c, "/api/runs", R"({"kind": "step", "to": 0.0, "duration": 0.5})");
  const json pd_run = wait_for_run(*c, json::parse(res->body)["id"].get<int>(), 15.0);
  CHECK(pd_run["summary"]["designed_step"]["y"].is_null());
  CHECK(pd_run["summary"]["designed_step"]["why"] == "the pd controller ran, not pole placement");
}

TEST_CASE("presets: saved on the server, validated, listed by name, kept across a restart, deleted") {
  const std::string dir = make_temp_dir("selftune-presets");
  {
    ServerProcess server({"--period", "0.01", "--no-realtime", "--token", "s3cret-token"}, dir);
    auto c = server.client();
    httplib::Headers auth = {{"Authorization", "Bearer s3cret-token"}};
    const std::string slow = R"({"pole_placement": {"zeta": 1, "wn": 1.5, "form": "2dof"}, "estimator": {"lambda": 0.98}})";
    CHECK(c->Put("/api/presets/slow%20and%20safe", slow, "application/json")->status == 401);  // a write: the token
    auto res = c->Put("/api/presets/slow%20and%20safe", auth, slow, "application/json");
    REQUIRE(res->status == 200);
    CHECK(json::parse(res->body)["name"] == "slow and safe");
    REQUIRE(c->Put("/api/presets/Fast", auth, R"({"pole_placement": {"zeta": 0.7, "wn": 6}, "pd": {"kp": 2}})",
                   "application/json")->status == 200);
    // Refused, naming the field, and nothing saved.
    const std::vector<std::pair<std::string, std::string>> bad = {
        {"/api/presets/x", R"({"setpoint": 1})"},                      // moves the motor: not a preset
        {"/api/presets/x", R"({"pole_placement": {"wn": 1000}})"},     // beyond pi / Ts
        {"/api/presets/x", R"({"pole_placement": {"hold_band": 1}})"}, // not a tuner's setting
        {"/api/presets/x", R"({})"},
        {"/api/presets/x", R"([1, 2])"},
        {"/api/presets/%20x", R"({"pd": {"kp": 1}})"},                  // a name with a leading space
        {"/api/presets/a%2Fb", R"({"pd": {"kp": 1}})"},
    };
    for (const auto& [path, body] : bad) {
      res = c->Put(path, auth, body, "application/json");
      REQUIRE(res);
      CAPTURE(path);
      CAPTURE(body);
      CHECK(((res->status == 400) || (res->status == 404)));
    }
    const json list = get_json(*c, "/api/presets");
    REQUIRE(list["presets"].size() == 2);
    CHECK(list["presets"][0]["name"] == "Fast");  // by name
    CHECK(list["presets"][1]["settings"] == json::parse(slow));
    // Applying one is a command like any other.
    REQUIRE(c->Post("/api/commands", auth, list["presets"][1]["settings"].dump(), "application/json")->status == 200);
    CHECK(get_json(*c, "/api/config")["pole_placement"]["wn"] == 1.5);
  }
  ServerProcess again({"--period", "0.01", "--no-realtime"}, dir);
  auto c = again.client();
  CHECK(get_json(*c, "/api/presets")["presets"].size() == 2);
  CHECK(c->Delete("/api/presets/Fast")->status == 200);
  CHECK(c->Delete("/api/presets/Fast")->status == 404);
  CHECK(get_json(*c, "/api/presets")["presets"].size() == 1);
  // A damaged or hand-edited file: the valid presets listed, the others left out and said so.
  const std::string damaged = make_temp_dir("selftune-presets-damaged");
  std::ofstream(damaged + "/presets.json")
      << R"({"presets": {"ok": {"settings": {"pd": {"kp": 1}}}, "bad": 3, "a/b": {"settings": {"pd": {"kp": 1}}},
                         "empty": {"settings": {}}, "none": {}}})";
  ServerProcess third({"--period", "0.01", "--no-realtime"}, damaged);
  auto c3 = third.client();
  const json listed = get_json(*c3, "/api/presets");
  REQUIRE(listed["presets"].size() == 1);
  CHECK(listed["presets"][0]["name"] == "ok");
  CHECK(listed["presets"][0]["saved_at"].is_null());
  CHECK(listed["error"].get<std::string>().find("4 preset(s)") != std::string::npos);
}

TEST_CASE("an uploaded experiment runs in virtual time beside the live loop, with selftune run's summary and log") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  const std::string file = std::string(SELFTUNE_SOURCE_DIR) + "/experiments/adaptive-step.json";
  std::ifstream in(file);
  std::stringstream text;
  text << in.rdbuf();
  const double t_before = get_json(*c, "/api/state")["sample"]["t"].get<double>();
  auto res = post(*c, "/api/experiments", text.str());
  REQUIRE(res);
  REQUIRE(res->status == 200);
  const json result = json::parse(res->body);
  // The same as the command line's, number for number: one code path.
  const auto [status, out] = run_selftune("run " + file);
  REQUIRE(status == 0);
  CHECK(result["summary"] == json::parse(out));
  const Csv csv = parse_csv(result["csv"].get<std::string>());
  CHECK(static_cast<std::int64_t>(csv.rows.size()) == result["samples"].get<std::int64_t>());
  CHECK(csv.header[0] == "t");
  // The live loop ran on meanwhile, untouched.
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  const json after = get_json(*c, "/api/state");
  CHECK(after["sample"]["t"].get<double>() > t_before);
  CHECK(after["status"]["health"] == "running");
  // Refused: an external plant (the server would run the program it names), too many samples, bad JSON.
  res = post(*c, "/api/experiments", R"({"plant": {"external": {"command": ["sh", "-c", "touch /tmp/selftune-pwned"]}}})");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["field"] == "plant.external");
  CHECK(!std::filesystem::exists("/tmp/selftune-pwned"));
  res = post(*c, "/api/experiments", R"({"duration": 3600, "sample_time": 0.001})");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["error"].get<std::string>().find("at most 200000") != std::string::npos);
  CHECK(post(*c, "/api/experiments", R"({"duration": )")->status == 400);
  // One at a time: a second while the first runs (0.4 s: the rig model's substeps) is 409.
  std::thread first([&server] {
    auto c2 = server.client();
    post(*c2, "/api/experiments",
         R"({"duration": 1900, "sample_time": 0.01, "plant": {"substep": 0.0001, "friction": {"coulomb": 0.01}}})");
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(50));
  bool busy = false;
  for (int i = 0; i < 200 && !busy; ++i) {
    busy = post(*c, "/api/experiments", R"({"duration": 1, "sample_time": 0.01})")->status == 409;
  }
  first.join();
  CHECK(busy);
}

namespace {

json experiment_run(const json& experiment) { return {{"kind", "experiment"}, {"experiment", experiment}}; }

}  // namespace

TEST_CASE("an experiment file runs on the live loop as a recorded run: each event at its sample, selftune run's motion") {
  // At 0.1 s the publisher sees every sample within half a period: every event is on time.
  ServerProcess server({"--period", "0.1", "--no-realtime"});
  auto c = server.client();
  const json experiment = json::parse(R"({
      "name": "live", "duration": 6, "sample_time": 0.1, "mode": "pd", "pd": {"kp": 2.0},
      "events": [{"t": 0, "setpoint": 1.0}, {"t": 2, "setpoint": 0.4}, {"t": 3.02, "pd": {"kp": 3}},
                 {"t": 4, "setpoint": -0.5}, {"t": 6, "setpoint": 0}]})");
  auto res = post(*c, "/api/runs", experiment_run(experiment).dump());
  REQUIRE(res->status == 201);
  const json run = wait_for_run(*c, json::parse(res->body)["id"].get<int>(), 20.0);
  REQUIRE(run["state"] == "done");
  CHECK(run["kind"] == "experiment");
  CHECK(run["samples"] == 61);  // t = 0 .. 6 s, as selftune run counts them
  const json& events = run["summary"]["events"];
  REQUIRE(events.size() == 5);
  const std::vector<double> applied = {0.0, 2.0, 3.1, 4.0, 6.0};  // 3.02 s: the first sample after it
  for (std::size_t i = 0; i < events.size(); ++i) {
    CAPTURE(i);
    CHECK(events[i]["late_samples"] == 0);
    CHECK(std::abs(events[i]["applied_t"].get<double>() - applied[i]) < 1e-9);
  }
  CHECK(run["summary"]["ended_by"].is_null());
  REQUIRE(run["summary"]["steps"].size() == 4);
  CHECK(std::abs(run["summary"]["steps"][1]["t"].get<double>() - 2.0) < 1e-9);  // from the run's start
  // The noise-free simulator from rest: the live log is `selftune run`'s, sample for sample.
  const std::string dir = make_temp_dir("selftune-live-experiment");
  std::ofstream(dir + "/live.json") << experiment.dump();
  const auto [status, out] = run_selftune("run " + dir + "/live.json --csv " + dir + "/offline.csv");
  REQUIRE(status == 0);
  std::ifstream offline_file(dir + "/offline.csv");
  std::stringstream offline_text;
  offline_text << offline_file.rdbuf();
  const Csv offline = parse_csv(offline_text.str());
  const Csv live = parse_csv(c->Get("/api/runs/" + std::to_string(run["id"].get<int>()) + "/log.csv")->body);
  REQUIRE(live.rows.size() == offline.rows.size());
  double worst = 0.0;
  for (std::size_t i = 0; i < live.rows.size(); ++i) {
    for (const char* name : {"r", "y", "u"}) {
      const double a = std::stod(live.rows[i][column(live, name)]), b = std::stod(offline.rows[i][column(offline, name)]);
      worst = std::max(worst, std::abs(a - b));
    }
  }
  MESSAGE("largest difference between the live run and selftune run (r, y, u): ", worst);
  CHECK(worst < 1e-12);
  // The settings the file left are the loop's now; nothing else changed.
  const json config = get_json(*c, "/api/config");
  CHECK(config["pd"]["kp"] == 3.0);
  CHECK(config["setpoint"] == 0.0);
}

TEST_CASE("a live experiment at 100 Hz and 1 kHz: events on their sample, never early, the last one (mode off) applied") {
  for (const double period : {0.01, 0.001}) {
    CAPTURE(period);
    // An unpinned 1 kHz loop on a shared machine overruns now and then: not what is tested here.
    ServerProcess server({"--period", std::to_string(period), "--no-realtime", "--max-overruns", "1000000"});
    auto c = server.client();
    // From 60 ms on: the publisher learns when the run began at its first round after (50 ms).
    const double duration = 0.06 + 300 * period;
    json experiment = {{"duration", duration}, {"mode", "pd"}, {"events", json::array()}};
    for (int i = 1; i <= 25; ++i) experiment["events"].push_back({{"t", 0.06 + (10.0 * i + 0.3) * period}, {"setpoint", 0.01 * i}});
    experiment["events"].push_back({{"t", duration}, {"mode", "off"}});  // at its very last sample
    auto res = post(*c, "/api/runs", experiment_run(experiment).dump());
    REQUIRE(res->status == 201);
    const int id = json::parse(res->body)["id"].get<int>();
    const json run = wait_for_run(*c, id, 20.0);
    REQUIRE(run["state"] == "done");
    const Csv log = parse_csv(c->Get("/api/runs/" + std::to_string(id) + "/log.csv")->body);
    std::vector<std::int64_t> late;
    for (const auto& e : run["summary"]["events"]) {
      REQUIRE(e["late_samples"].is_number());
      const std::int64_t k = e["late_samples"].get<std::int64_t>();
      late.push_back(k);
      CHECK(k >= 0);                                      // never early
      CHECK(k <= static_cast<std::int64_t>(0.05 / period) + 2);  // at worst the regular round's
      const auto row = static_cast<std::size_t>(std::llround(e["applied_t"].get<double>() / period));
      REQUIRE(row < log.rows.size());
      if (e["index"].get<int>() == 25) {
        CHECK(log.rows[row][column(log, "mode")] == "off");  // the final mode off is in the run
        CHECK(log.rows[row - 1][column(log, "mode")] == "pd");
        continue;
      }
      // The log agrees: the setpoint changes at the sample the summary names.
      const double r = 0.01 * (e["index"].get<double>() + 1);
      CHECK(std::stod(log.rows[row][column(log, "r")]) == doctest::Approx(r));
      CHECK(std::stod(log.rows[row - 1][column(log, "r")]) != doctest::Approx(r));
    }
    CHECK(get_json(*c, "/api/config")["mode"] == "off");
    std::sort(late.begin(), late.end());
    MESSAGE("samples late at " << 1 / period << " Hz, 26 events: median " << late[13] << ", worst " << late.back());
  }
}

TEST_CASE("a STOP, mode off or a fault ends a live experiment: no later event is applied, the log is kept") {
  ServerProcess server({"--period", "0.02", "--no-realtime"});
  auto c = server.client();
  const json experiment = json::parse(R"({"duration": 2, "mode": "pd",
      "events": [{"t": 0.1, "setpoint": 0.5}, {"t": 0.8, "mode": "pd", "setpoint": 1.0}, {"t": 1.2, "setpoint": 2.0}]})");
  struct Case {
    const char* name;
    std::string path, body;
    std::string ended_by;
  };
  const std::vector<Case> cases = {
      {"STOP", "/api/stop", "", "STOP by "},
      {"mode off", "/api/commands", R"({"mode": "off"})", "mode off"},
      {"fault", "/api/commands", R"({"inject": {"sensor": "read_error"}})", "fault: sensor_read"},
  };
  for (const auto& k : cases) {
    CAPTURE(k.name);
    auto res = post(*c, "/api/runs", experiment_run(experiment).dump());
    REQUIRE(res->status == 201);
    const int id = json::parse(res->body)["id"].get<int>();
    const auto started = std::chrono::steady_clock::now();
    std::this_thread::sleep_for(std::chrono::milliseconds(400));
    res = k.body.empty() ? c->Post(k.path) : post(*c, k.path, k.body);
    REQUIRE(res->status == 200);
    const json run = wait_for_run(*c, id, 10.0);
    CHECK(run["state"] == "interrupted");
    const std::string ended_by = run["summary"]["ended_by"].is_string() ? run["summary"]["ended_by"].get<std::string>() : "";
    CHECK(ended_by.rfind(k.ended_by, 0) == 0);
    const json& events = run["summary"]["events"];
    REQUIRE(events.size() == 3);
    CHECK(events[0]["applied_t"].is_number());
    CHECK(events[1]["applied_t"].is_null());
    CHECK(events[2]["applied_t"].is_null());
    // After the events' times the loop still has the state the person left it in.
    std::this_thread::sleep_until(started + std::chrono::milliseconds(1600));
    const json state = get_json(*c, "/api/state");
    CHECK(state["settings"]["setpoint"] == 0.5);
    CHECK(state["settings"]["mode"] == "off");
    const Csv log = parse_csv(c->Get("/api/runs/" + std::to_string(id) + "/log.csv")->body);
    CHECK(log.rows.size() >= 15);  // the samples up to the end are kept
    CHECK(static_cast<std::int64_t>(log.rows.size()) == run["samples"].get<std::int64_t>());
    // Back to a running loop for the next case.
    REQUIRE(post(*c, "/api/commands", R"([{"inject": {"sensor": "none"}}, {"clear_fault": true}, {"resume": true},
                                          {"mode": "pd", "setpoint": 0}])")->status == 200);
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
  }
  // The experiment's own mode off is not a person's, a person's mode off while it is off is;
  // a person's tuning while it runs is neither.
  // A STOP, a resume and a mode at once, between two publish rounds: still a STOP.
  {
    auto res = post(*c, "/api/runs", experiment_run(experiment).dump());
    REQUIRE(res->status == 201);
    const int id = json::parse(res->body)["id"].get<int>();
    std::this_thread::sleep_for(std::chrono::milliseconds(400));
    REQUIRE(c->Post("/api/stop")->status == 200);
    REQUIRE(post(*c, "/api/commands", R"([{"resume": true}, {"mode": "pd"}])")->status == 200);
    const json run = wait_for_run(*c, id, 10.0);
    CHECK(run["state"] == "interrupted");
    CHECK(run["summary"]["events"][1]["applied_t"].is_null());
    std::this_thread::sleep_for(std::chrono::milliseconds(1200));
    CHECK(get_json(*c, "/api/config")["setpoint"] == 0.5);  // the events at 0.8 and 1.2 s did not come
  }
  const json own_off = json::parse(R"({"duration": 1.2, "mode": "off", "events": [{"t": 0.8, "mode": "pd", "setpoint": 1}]})");
  auto res = post(*c, "/api/runs", experiment_run(own_off).dump());
  REQUIRE(res->status == 201);
  int id = json::parse(res->body)["id"].get<int>();
  std::this_thread::sleep_for(std::chrono::milliseconds(400));
  CHECK(get_json(*c, "/api/runs/" + std::to_string(id))["state"] == "recording");
  REQUIRE(post(*c, "/api/commands", R"({"mode": "off"})")->status == 200);
  json run = wait_for_run(*c, id, 10.0);
  CHECK(run["state"] == "interrupted");
  CHECK(run["summary"]["ended_by"] == "mode off");
  CHECK(get_json(*c, "/api/state")["settings"]["mode"] == "off");
  const json tuned = json::parse(R"({"duration": 1.2, "mode": "pd", "events": [{"t": 0.8, "setpoint": 0.7}]})");
  res = post(*c, "/api/runs", experiment_run(tuned).dump());
  REQUIRE(res->status == 201);
  id = json::parse(res->body)["id"].get<int>();
  std::this_thread::sleep_for(std::chrono::milliseconds(400));
  REQUIRE(post(*c, "/api/commands", R"({"pd": {"kp": 2.5}})")->status == 200);
  run = wait_for_run(*c, id, 10.0);
  CHECK(run["state"] == "done");
  CHECK(run["summary"]["events"][0]["applied_t"].is_number());
  CHECK(get_json(*c, "/api/state")["settings"]["setpoint"] == 0.7);
  // A STOP after the last event ends it too: the figures must not take the stopped motor for
  // the experiment's. And under a latched STOP none starts.
  res = post(*c, "/api/runs", experiment_run(tuned).dump());
  REQUIRE(res->status == 201);
  id = json::parse(res->body)["id"].get<int>();
  std::this_thread::sleep_for(std::chrono::milliseconds(1000));
  REQUIRE(c->Post("/api/stop")->status == 200);
  run = wait_for_run(*c, id, 10.0);
  CHECK(run["state"] == "interrupted");
  CHECK(run["summary"]["events"][0]["applied_t"].is_number());
  CHECK(run["summary"]["ended_by"].get<std::string>().rfind("STOP by ", 0) == 0);
  res = post(*c, "/api/runs", experiment_run(json::parse(R"({"duration": 1})")).dump());
  CHECK(res->status == 409);
  CHECK(json::parse(res->body)["error"].get<std::string>().find("resume it before") != std::string::npos);
}

TEST_CASE("a live experiment is refused whole, naming the field as in the file, and nothing starts") {
  ServerProcess server({"--period", "0.05", "--no-realtime"});
  auto c = server.client();
  const std::vector<std::pair<std::string, std::string>> bad = {
      {R"({"kind": "experiment"})", "experiment"},
      {R"({"kind": "experiment", "experiment": {"duration": 5}, "duration": 3})", "duration"},
      {R"({"kind": "experiment", "experiment": {"duration": 5, "sample_time": 0.01}})", "experiment.sample_time"},
      {R"({"kind": "experiment", "experiment": {"duration": 5, "events": [{"t": 1}]}})", "experiment.events[0]"},
      {R"({"kind": "experiment", "experiment": {"duration": 5, "pole_placement": {"zeta": -1}}})", "experiment.pole_placement.zeta"},
      // The last event is checked against what the ones before it leave, before the run starts.
      {R"({"kind": "experiment", "experiment": {"duration": 5, "events": [{"t": 1, "setpoint": 1},
          {"t": 2, "estimator": {"order": 3}}]}})", "experiment.events[1].estimator.order"},
      {R"({"kind": "experiment", "experiment": {"duration": 5, "events": [{"t": 4, "pd": {"kp": 1e9}}, {"t": 1, "setpoint": 1}]}})",
       "experiment.events[0].pd.kp"},
      {R"({"kind": "experiment", "experiment": {"duration": 5, "plant": {"external": {"command": ["touch", "/tmp/selftune-pwned"]}}}})",
       "experiment.plant"},
  };
  for (const auto& [body, field] : bad) {
    CAPTURE(body);
    auto res = post(*c, "/api/runs", body);
    REQUIRE(res);
    CHECK(res->status == 400);
    CHECK(json::parse(res->body)["field"] == field);
  }
  CHECK(get_json(*c, "/api/runs").empty());
  CHECK(!std::filesystem::exists("/tmp/selftune-pwned"));
  // In fault, or while another run records: 409.
  REQUIRE(post(*c, "/api/commands", R"({"inject": {"sensor": "read_error"}})")->status == 200);
  wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "fault"; }, 5.0);
  auto res = post(*c, "/api/runs", R"({"kind": "experiment", "experiment": {"duration": 1}})");
  CHECK(res->status == 409);
  CHECK(json::parse(res->body)["error"].get<std::string>().find("in fault") != std::string::npos);
  REQUIRE(post(*c, "/api/commands", R"([{"inject": {"sensor": "none"}}, {"clear_fault": true}, {"resume": true}])")->status == 200);
  REQUIRE(post(*c, "/api/runs", R"({"kind": "record", "duration": 2})")->status == 201);
  CHECK(post(*c, "/api/runs", R"({"kind": "experiment", "experiment": {"duration": 1}})")->status == 409);
}

TEST_CASE("run lifecycle: a wait answers when the run ends, cancel keeps the log, wall-clock times, pages newest first") {
  const std::string dir = make_temp_dir("selftune-lifecycle");
  using std::chrono::steady_clock;
  auto ms_since_epoch = [] {
    return std::chrono::duration_cast<std::chrono::milliseconds>(std::chrono::system_clock::now().time_since_epoch()).count();
  };
  json first;
  {
    ServerProcess server({"--period", "0.01", "--no-realtime"}, dir);
    auto c = server.client();
    auto waiter = server.client();
    // A wait that outlasts the run answers when it ends, not later.
    auto res = post(*c, "/api/runs", R"({"kind": "record", "duration": 1})");
    REQUIRE(res->status == 201);
    const auto posted = steady_clock::now();
    const std::int64_t posted_ms = ms_since_epoch();
    res = waiter->Get("/api/runs/1?wait=30");
    const double waited = std::chrono::duration<double>(steady_clock::now() - posted).count();
    REQUIRE(res->status == 200);
    first = json::parse(res->body);
    CHECK(first["state"] == "done");
    MESSAGE("a wait on a 1 s run answered after " << waited << " s");
    CHECK(waited < 1.5);
    const std::int64_t started = first["started_at"].get<std::int64_t>(), ended = first["ended_at"].get<std::int64_t>();
    CHECK(std::abs(started - posted_ms) < 200);
    // 100 samples: 990 ms from the first to the last, more if the loop skipped deadlines.
    CHECK(ended - started >= 975);
    CHECK(ended - started < 1300);
    // On an ended run: at once.
    auto t0 = steady_clock::now();
    CHECK(json::parse(waiter->Get("/api/runs/1?wait=30")->body)["state"] == "done");
    CHECK(steady_clock::now() - t0 < std::chrono::milliseconds(200));
    // A wait that runs out answers with the run as it stands.
    res = post(*c, "/api/runs", R"({"kind": "prbs", "duration": 60})");
    REQUIRE(res->status == 201);
    t0 = steady_clock::now();
    res = waiter->Get("/api/runs/2?wait=0.3");
    const double short_wait = std::chrono::duration<double>(steady_clock::now() - t0).count();
    CHECK(json::parse(res->body)["state"] == "recording");
    CHECK(short_wait >= 0.3);
    CHECK(short_wait < 0.5);  // within a publish round (50 ms) and a little
    CHECK(json::parse(res->body)["ended_at"].is_null());
    // Cancel: the waits in flight see it; the log stays; the PRBS run's end (PRBS off) applies.
    // At most 32 waits at a time: each holds a connection.
    std::vector<std::thread> waiting;
    std::atomic<int> saw_cancelled{0};
    for (int i = 0; i < 32; ++i) {
      waiting.emplace_back([&] {
        auto w = server.client();
        auto r = w->Get("/api/runs/2?wait=30");
        if (r && json::parse(r->body)["state"] == "cancelled") ++saw_cancelled;
      });
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(500));
    res = waiter->Get("/api/runs/2?wait=30");
    CHECK(res->status == 503);
    res = post(*c, "/api/runs/2/cancel", "{}");
    REQUIRE(res->status == 200);
    for (auto& t : waiting) t.join();
    CHECK(saw_cancelled == 32);
    const json cancelled = json::parse(res->body);
    CHECK(cancelled["state"] == "cancelled");
    CHECK(cancelled["samples"].get<int>() > 30);
    CHECK(cancelled["ended_at"].is_number_integer());
    const Csv log = parse_csv(c->Get("/api/runs/2/log.csv")->body);
    CHECK(static_cast<int>(log.rows.size()) == cancelled["samples"].get<int>());
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
    CHECK(get_json(*c, "/api/config")["prbs"]["enabled"] == false);
    // Refused: an ended run (409), an unknown one (404), a body with keys, bad waits.
    CHECK(post(*c, "/api/runs/2/cancel", "{}")->status == 409);
    CHECK(post(*c, "/api/runs/9/cancel", "{}")->status == 404);
    CHECK(post(*c, "/api/runs/2/cancel", R"({"now": true})")->status == 400);
    for (const char* bad : {"wait=-1", "wait=61", "wait=1e3", "wait=", "wait=1&wait=2", "timeout=1", "wait=.5"}) {
      CAPTURE(bad);
      res = c->Get(std::string("/api/runs/1?") + bad);
      CHECK(res->status == 400);
    }
    for (int i = 0; i < 3; ++i) {
      REQUIRE(post(*c, "/api/runs", R"({"kind": "record", "duration": 0.05})")->status == 201);
      wait_for_run(*c, 3 + i, 5.0);
    }
    // Pages, newest first; without a query, the list as before (every run, oldest first).
    json page = get_json(*c, "/api/runs?limit=2");
    REQUIRE(page["runs"].size() == 2);
    CHECK(page["runs"][0]["id"] == 5);
    CHECK(page["runs"][1]["id"] == 4);
    CHECK(page["next_before"] == 4);
    page = get_json(*c, "/api/runs?limit=2&before=4&summary=0");
    CHECK(page["runs"][0]["id"] == 3);
    CHECK(page["runs"][1]["id"] == 2);
    CHECK(!page["runs"][0].contains("summary"));
    CHECK(page["next_before"] == 2);
    page = get_json(*c, "/api/runs?limit=2&before=2");
    CHECK(page["runs"].size() == 1);
    CHECK(page["next_before"].is_null());
    CHECK(get_json(*c, "/api/runs")[0]["id"] == 1);
    for (const char* bad : {"limit=0", "limit=1001", "limit=abc", "limit=1.5", "before=0", "summary=2", "sort=id", "limit=1&limit=1"}) {
      CAPTURE(bad);
      res = c->Get(std::string("/api/runs?") + bad);
      CHECK(res->status == 400);
      CHECK(json::parse(res->body)["field"].get<std::string>() == std::string(bad).substr(0, std::string(bad).find('=')));
    }
  }
  // The times are kept across a restart.
  ServerProcess again({"--period", "0.01", "--no-realtime"}, dir);
  auto c = again.client();
  const json kept = get_json(*c, "/api/runs/1");
  CHECK(kept["started_at"] == first["started_at"]);
  CHECK(kept["ended_at"] == first["ended_at"]);
}

TEST_CASE("a step run's log downloads as CSV and shows the position reaching the setpoint") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  auto res = post(*c, "/api/runs", R"({"kind": "step", "to": 1.0, "duration": 4})");
  REQUIRE(res);
  REQUIRE(res->status == 201);
  const json started = json::parse(res->body);
  const int id = started["id"];
  CHECK(started["samples_wanted"] == 400);
  // Only one run at a time.
  res = post(*c, "/api/runs", R"({"kind": "prbs"})");
  CHECK(res->status == 409);

  const json run = wait_for_run(*c, id, 10.0);
  REQUIRE(run["state"] == "done");
  CHECK(run["samples"] == 400);
  const json step = run["summary"]["step"];
  CHECK(step["to"] == 1.0);
  CHECK(step["prbs_on"] == false);
  // Settled on the noiseless simulator: no sample-to-sample noise to speak of.
  CHECK(step["noise"].get<double>() >= 0.0);
  CHECK(step["noise"].get<double>() < 1e-4);

  res = c->Get("/api/runs/" + std::to_string(id) + "/log.csv");
  REQUIRE(res);
  REQUIRE(res->status == 200);
  CHECK(res->get_header_value("Content-Type").find("text/csv") == 0);
  const Csv csv = parse_csv(res->body);
  CHECK(csv.comments.size() >= 4);
  REQUIRE(csv.header.size() == 25);  // 17, the four deviations, u_applied, design, fallback, robustness
  CHECK(csv.header[0] == "t");
  CHECK(csv.rows.size() == 400);
  for (const auto& row : csv.rows) REQUIRE(row.size() == 25);
  const double final_y = std::stod(csv.rows.back()[column(csv, "y")]);
  CHECK(std::abs(final_y - 1.0) < 0.02);
  // The run's summary is computed from exactly these samples.
  double peak = 0.0, last_outside = -1.0;
  const double t0 = std::stod(csv.rows.front()[0]);
  for (const auto& row : csv.rows) {
    const double y = std::stod(row[column(csv, "y")]), t = std::stod(row[0]);
    peak = std::max(peak, y);
    if (std::abs(y - 1.0) > 0.02 * std::abs(1.0 - step["from"].get<double>())) last_outside = t;
  }
  CHECK(step["overshoot_pct"].get<double>() == doctest::Approx(100.0 * std::max(0.0, peak - 1.0) / (1.0 - step["from"].get<double>())));
  CHECK(step["settling_time"].get<double>() == doctest::Approx(last_outside + 0.01 - t0));
  CHECK(std::stod(csv.rows.front()[column(csv, "r")]) == 1.0);
  // Sample times are consecutive: nothing lost between the loop and the file.
  for (std::size_t i = 1; i < csv.rows.size(); ++i) {
    REQUIRE(std::stod(csv.rows[i][0]) - std::stod(csv.rows[i - 1][0]) == doctest::Approx(0.01).epsilon(1e-6));
  }
  const json runs = get_json(*c, "/api/runs");
  REQUIRE(runs.size() == 1);
  CHECK(runs[0]["id"] == id);
}

TEST_CASE("identification with PRBS converges to the simulator's true values, and off freezes the estimates") {
  ServerProcess server({"--period", "0.005", "--no-realtime"});
  auto c = server.client();
  REQUIRE(post(*c, "/api/commands", R"({"setpoint": 1.0})")->status == 200);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  json state = get_json(*c, "/api/state");
  CHECK(state["sample"]["estimates"]["b1"] == 0.0);  // identification is off by default
  CHECK(state["sample"]["estimates_std"]["b1"].is_null());  // no deviation before any update
  REQUIRE(post(*c, "/api/commands", R"({"identification": true, "prbs": {"enabled": true}})")->status == 200);
  const json truth = state["true_parameters"];
  auto close_to_truth = [&truth](const json& s) {
    for (const char* k : {"a1", "a2", "b1", "b2"}) {
      const double est = s["sample"]["estimates"][k].get<double>(), tru = truth[k].get<double>();
      if (std::abs(est - tru) > 0.01 * std::abs(tru)) return false;
    }
    return true;
  };
  state = wait_for_state(*c, close_to_truth, 15.0);
  REQUIRE(close_to_truth(state));
  CHECK(state["status"]["identification"] != "off");
  for (const char* k : {"a1", "a2", "b1", "b2"}) CHECK(state["sample"]["estimates_std"][k].get<double>() > 0.0);
  REQUIRE(post(*c, "/api/commands", R"({"identification": false, "prbs": {"enabled": false}})")->status == 200);
  const json frozen = get_json(*c, "/api/state")["sample"]["estimates"];
  REQUIRE(post(*c, "/api/commands", R"({"setpoint": 2.0})")->status == 200);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  state = get_json(*c, "/api/state");
  CHECK(state["sample"]["estimates"] == frozen);
  CHECK(state["status"]["identification"] == "off");
  // And reset puts them back to theta0, with no deviation.
  REQUIRE(post(*c, "/api/commands", R"({"reset_estimator": true})")->status == 200);
  state = get_json(*c, "/api/state");
  CHECK(state["sample"]["estimates"]["b1"] == 0.0);
  CHECK(state["sample"]["estimates_std"]["b1"].is_null());
}

TEST_CASE("a write token: reads are open, writes need Authorization: Bearer") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--token", "s3cret-token"});
  auto c = server.client();
  CHECK(c->Get("/api/state")->status == 200);
  auto res = post(*c, "/api/commands", R"({"setpoint": 1})");
  REQUIRE(res);
  CHECK(res->status == 401);
  CHECK(res->get_header_value("WWW-Authenticate") == "Bearer");
  httplib::Headers wrong = {{"Authorization", "Bearer nope"}};
  CHECK(c->Post("/api/commands", wrong, R"({"setpoint": 1})", "application/json")->status == 401);
  CHECK(c->Patch("/api/config", R"({"setpoint": 1})", "application/json")->status == 401);
  CHECK(post(*c, "/api/runs", R"({"kind": "step", "to": 1})")->status == 401);
  CHECK(get_json(*c, "/api/config")["setpoint"] == 0.0);
  httplib::Headers right = {{"Authorization", "Bearer s3cret-token"}};
  res = c->Post("/api/commands", right, R"({"setpoint": 1})", "application/json");
  REQUIRE(res);
  CHECK(res->status == 200);
  CHECK(get_json(*c, "/api/config")["setpoint"] == 1.0);
}

TEST_CASE("start-up refusals: beyond loopback without a token, bad options, exit status 2") {
  auto [status, out] = run_selftune("serve --bind 0.0.0.0 --port 0 --no-realtime");
  CHECK(status == 2);
  CHECK(out.find("--token") != std::string::npos);
  std::tie(status, out) = run_selftune("serve --period 5 --port 0");
  CHECK(status == 2);
  CHECK(out.find("--period") != std::string::npos);
  std::tie(status, out) = run_selftune("serve --driver quantum --port 0");
  CHECK(status == 2);
  // Virtual time is for the simulator only, and bounded.
  std::tie(status, out) = run_selftune("serve --fast-forward 7200 --port 0 --no-realtime");
  CHECK(status == 2);
  CHECK(out.find("--fast-forward 7200 must be in [0, 3600] s") != std::string::npos);
  std::tie(status, out) = run_selftune("serve --driver comedi --fast-forward 10 --port 0 --no-realtime");
  CHECK(status == 2);
  CHECK(out.find("--fast-forward needs the simulator") != std::string::npos);
  std::tie(status, out) = run_selftune("serve --config /nonexistent.json --port 0");
  CHECK(status == 2);
  CHECK(out.find("cannot open") != std::string::npos);
  // A missing Comedi device: one clear line at start-up.
  const std::string dir = make_temp_dir("selftune-comedi");
  std::ofstream(dir + "/rig.json") << R"({"comedi": {"device": "/dev/comedi-missing", "ai": {"aref": "diff"}},
      "voltage_limit": 3, "safety": {"position_min": -1, "position_max": 1, "max_rate": 20}})";
  std::tie(status, out) = run_selftune("serve --driver comedi --config " + dir + "/rig.json --port 0 --no-realtime");
  CHECK(status == 2);
  CHECK(out.find("cannot open /dev/comedi-missing: No such file or directory") != std::string::npos);
  std::ofstream(dir + "/bad.json") << R"({"comedi": {"ai": {"aref": "diag"}}})";
  std::tie(status, out) = run_selftune("serve --driver comedi --config " + dir + "/bad.json --port 0 --no-realtime");
  CHECK(status == 2);
  CHECK(out.find("comedi.ai.aref") != std::string::npos);
  std::ofstream(dir + "/typo.json") << R"({"comedi": {"sensor_gian": 1}})";
  std::tie(status, out) = run_selftune("serve --driver comedi --config " + dir + "/typo.json --port 0 --no-realtime");
  CHECK(status == 2);
  CHECK(out.find("unknown field comedi.sensor_gian") != std::string::npos);
}

namespace {

/// A kernel CPU list such as "0-2,5" as a set.
std::set<int> parse_cpu_list(const std::string& list) {
  std::set<int> cpus;
  std::stringstream in(list);
  for (std::string range; std::getline(in, range, ',');) {
    const auto dash = range.find('-');
    const int low = std::stoi(range.substr(0, dash));
    const int high = dash == std::string::npos ? low : std::stoi(range.substr(dash + 1));
    for (int cpu = low; cpu <= high; ++cpu) cpus.insert(cpu);
  }
  return cpus;
}

/// The CPUs each thread of `pid` may run on, by thread name.
std::vector<std::pair<std::string, std::set<int>>> thread_cpus(pid_t pid) {
  std::vector<std::pair<std::string, std::set<int>>> out;
  const std::string task_dir = "/proc/" + std::to_string(pid) + "/task";
  for (const auto& task : std::filesystem::directory_iterator(task_dir)) {
    std::string name;
    std::ifstream(task.path() / "comm") >> name;
    std::ifstream status(task.path() / "status");
    for (std::string line; std::getline(status, line);) {
      if (line.rfind("Cpus_allowed_list:", 0) != 0) continue;
      out.emplace_back(name, parse_cpu_list(line.substr(line.find_last_of("\t ") + 1)));
    }
  }
  return out;
}

}  // namespace

TEST_CASE("--rt-cpu pins the loop thread to one CPU and keeps every other thread off it") {
  cpu_set_t allowed;
  CPU_ZERO(&allowed);
  REQUIRE(sched_getaffinity(0, sizeof allowed, &allowed) == 0);
  int first = -1;
  int last = -1;
  for (int cpu = 0; cpu < CPU_SETSIZE; ++cpu) {
    if (!CPU_ISSET(cpu, &allowed)) continue;
    if (first < 0) first = cpu;
    last = cpu;
  }

  // A CPU outside the affinity mask: refused at start-up, naming the CPUs it may use.
  auto [status, out] = run_selftune("serve --rt-cpu " + std::to_string(CPU_SETSIZE - 1) + " --port 0 --no-realtime");
  CHECK(status == 2);
  CHECK(out.find("is not a CPU this process may use (" + std::to_string(first)) != std::string::npos);
  std::tie(status, out) = run_selftune("serve --rt-cpu -3 --port 0 --no-realtime");
  CHECK(status == 2);
  CHECK(out.find("--rt-cpu") != std::string::npos);

  {
    ServerProcess server({"--period", "0.01", "--no-realtime", "--rt-cpu", std::to_string(first)});
    auto c = server.client();
    CHECK(get_json(*c, "/api/state")["loop"]["cpu"] == first);
    int loop_threads = 0;
    for (const auto& [name, cpus] : thread_cpus(server.pid())) {
      if (name == "selftune-rt") {
        ++loop_threads;
        CHECK(cpus == std::set<int>{first});
      } else if (first != last) {
        // Every other thread (HTTP workers, publisher, log writer) may use any CPU but that one.
        CHECK_MESSAGE(cpus.count(first) == 0, name << " may run on CPU " << first);
        CHECK_MESSAGE(cpus.count(last) == 1, name << " may not run on CPU " << last);
      }
    }
    CHECK(loop_threads == 1);
  }
  {
    // Realtime, where the default would pin: -1 leaves every thread where the kernel puts it.
    ServerProcess server({"--period", "0.01", "--rt-cpu", "-1"});
    auto c = server.client();
    CHECK(get_json(*c, "/api/state")["loop"]["cpu"].is_null());
    for (const auto& [name, cpus] : thread_cpus(server.pid())) {
      CHECK_MESSAGE(static_cast<int>(cpus.size()) == CPU_COUNT(&allowed), name << " is pinned");
    }
  }
}

namespace {

/// Whether this process's effective capability set has capability number `bit`.
bool has_capability(int bit) {
  std::ifstream status("/proc/self/status");
  for (std::string line; std::getline(status, line);) {
    if (line.rfind("CapEff:", 0) == 0) return ((std::stoull(line.substr(7), nullptr, 16) >> bit) & 1) != 0;
  }
  return false;
}

constexpr int kCapSetpcap = 8;
constexpr int kCapIpcLock = 14;
constexpr int kCapSysNice = 23;

}  // namespace

TEST_CASE("realtime: SCHED_FIFO, locked memory and the last CPU when permitted, one warning line each when not") {
  // What the kernel will grant the server, a child with this process's capabilities and limits.
  rlimit rtprio{};
  rlimit memlock{};
  REQUIRE(getrlimit(RLIMIT_RTPRIO, &rtprio) == 0);
  REQUIRE(getrlimit(RLIMIT_MEMLOCK, &memlock) == 0);
  const bool may_fifo = has_capability(kCapSysNice) || rtprio.rlim_cur >= 80;
  const bool may_lock = has_capability(kCapIpcLock) || memlock.rlim_cur == RLIM_INFINITY;
  // A finite memlock limit of 16 MB or more may or may not cover the process: no expectation.
  const bool lock_refused = !may_lock && memlock.rlim_cur < (16u << 20);
  {
    ServerProcess server({"--period", "0.01"});
    auto c = server.client();
    const json loop = get_json(*c, "/api/state")["loop"];
    CHECK(loop["sched_fifo"] == may_fifo);
    if (may_lock) CHECK(loop["memory_locked"] == true);
    if (lock_refused) CHECK(loop["memory_locked"] == false);
    cpu_set_t allowed;
    CPU_ZERO(&allowed);
    REQUIRE(sched_getaffinity(0, sizeof allowed, &allowed) == 0);
    int last = -1;
    for (int cpu = 0; cpu < CPU_SETSIZE; ++cpu) {
      if (CPU_ISSET(cpu, &allowed)) last = cpu;
    }
    if (CPU_COUNT(&allowed) >= 2) CHECK(loop["cpu"] == last);
    else CHECK(loop["cpu"].is_null());

    // The kernel's view: the loop thread's policy (field 41 of stat, 1 = SCHED_FIFO) and locked pages.
    int fifo_threads = 0;
    const std::string proc = "/proc/" + std::to_string(server.pid());
    for (const auto& task : std::filesystem::directory_iterator(proc + "/task")) {
      std::string name;
      std::ifstream(task.path() / "comm") >> name;
      std::string stat;
      std::getline(std::ifstream(task.path() / "stat"), stat);
      std::istringstream fields(stat.substr(stat.rfind(')') + 2));  // after "pid (comm) "
      std::string field;
      for (int i = 3; i <= 41; ++i) fields >> field;
      if (field == "1") {
        ++fifo_threads;
        CHECK(name == "selftune-rt");
      }
    }
    CHECK(fifo_threads == (may_fifo ? 1 : 0));
    long locked_kb = 0;
    std::ifstream status(proc + "/status");
    for (std::string line; std::getline(status, line);) {
      if (line.rfind("VmLck:", 0) == 0) locked_kb = std::stol(line.substr(6));
    }
    if (loop["memory_locked"] == true) CHECK(locked_kb > 1024);  // at least the loop thread's 1 MB stack
    else CHECK(locked_kb == 0);
  }

  // Refused: without CAP_SYS_NICE and CAP_IPC_LOCK (setpriv drops them; needs CAP_SETPCAP) and
  // with limits too small, it still runs, after one warning line for each.
  if (!has_capability(kCapSetpcap) || rtprio.rlim_cur >= 80 || memlock.rlim_cur >= (16u << 20) ||
      std::system("setpriv --version >/dev/null 2>&1") != 0) {
    MESSAGE("cannot drop capabilities here (or the limits grant them): the refused case is not tested");
    return;
  }
  const std::string dir = make_temp_dir("selftune-nocaps");
  auto [status, out] = run_selftune_under(
      "timeout -s TERM 2 setpriv --bounding-set=-sys_nice,-ipc_lock --inh-caps=-sys_nice,-ipc_lock",
      "serve --port 0 --period 0.01 --log-dir " + dir);
  CHECK(status == 124);  // timeout's status: it ran until the SIGTERM
  CHECK(out.find("selftune: serving http://127.0.0.1:") != std::string::npos);
  CHECK(out.find("selftune: warning: SCHED_FIFO not permitted (Operation not permitted)") != std::string::npos);
  CHECK(out.find("selftune: warning: mlockall not permitted (") != std::string::npos);
  CHECK(out.find("SIGTERM: output to 0 V") != std::string::npos);
}

TEST_CASE("too many stream clients get 503, not a starved API") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--max-stream-clients", "2"});
  std::atomic<bool> stop{false};
  std::vector<std::thread> streams;
  for (int i = 0; i < 2; ++i) {
    streams.emplace_back([&server, &stop] {
      auto c = server.client();
      c->Get("/api/stream", [&](const char*, std::size_t) { return !stop.load(); });
    });
  }
  auto c = server.client();
  wait_for_state(*c, [](const json& s) { return s["stream_clients"] == 2; }, 5.0);
  auto res = c->Get("/api/stream");
  REQUIRE(res);
  CHECK(res->status == 503);
  CHECK(c->Get("/api/state")->status == 200);  // the API still answers
  stop = true;
  for (auto& t : streams) t.join();
}

TEST_CASE("SIGTERM: exit 0 within a second, the run's log is complete CSV") {
  ServerProcess server({"--period", "0.005", "--no-realtime"});
  auto c = server.client();
  auto res = post(*c, "/api/runs", R"({"kind": "prbs", "duration": 60})");
  REQUIRE(res->status == 201);
  const int id = json::parse(res->body)["id"];
  std::this_thread::sleep_for(std::chrono::milliseconds(1500));
  const auto [status, seconds] = server.stop(SIGTERM);
  CHECK(status == 0);
  CHECK(seconds < 1.0);
  const std::string dir = server.log_dir();
  std::ifstream meta_in(dir + "/run-" + std::to_string(id) + ".json");
  const json meta = json::parse(meta_in);
  CHECK(meta["state"] == "interrupted");
  std::ifstream log_in(dir + "/" + meta["log_file"].get<std::string>());
  std::stringstream text;
  text << log_in.rdbuf();
  const Csv csv = parse_csv(text.str());
  REQUIRE(csv.header.size() == 25);  // 17, the four deviations, u_applied, design, fallback, robustness
  CHECK(csv.rows.size() >= 200);  // about 300 samples in 1.5 s at 200 Hz
  CHECK(static_cast<std::int64_t>(csv.rows.size()) == meta["samples"].get<std::int64_t>());
  for (const auto& row : csv.rows) REQUIRE(row.size() == 25);
  CHECK(text.str().back() == '\n');

  // A new server starts cleanly on the same folder and lists the interrupted run.
  ServerProcess again({"--period", "0.01", "--no-realtime"}, dir);
  auto c2 = again.client();
  const json runs = get_json(*c2, "/api/runs");
  REQUIRE(runs.size() == 1);
  CHECK(runs[0]["state"] == "interrupted");
  CHECK(c2->Get("/api/runs/" + std::to_string(id) + "/log.csv")->status == 200);
  res = post(*c2, "/api/runs", R"({"kind": "step", "to": 0.5, "duration": 0.5})");
  REQUIRE(res->status == 201);
  CHECK(json::parse(res->body)["id"] == id + 1);
}

TEST_CASE("a failing sensor or a stalled loop: 0 V, fault reported, cleared by a command") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--max-overruns", "3"});
  auto c = server.client();
  REQUIRE(post(*c, "/api/commands", R"({"setpoint": 1.0})")->status == 200);
  wait_for_state(*c, [](const json& s) { return std::abs(s["sample"]["y"].get<double>() - 1.0) < 0.05; }, 5.0);
  REQUIRE(post(*c, "/api/commands", R"({"setpoint": 2.0, "inject": {"sensor": "read_error"}})")->status == 200);
  json state = wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "fault"; }, 2.0);
  REQUIRE(state["status"]["health"] == "fault");
  CHECK(state["status"]["fault"]["reason"] == "sensor_read");
  CHECK(state["status"]["fault"]["io"] == "io_error");
  CHECK(state["sample"]["u"] == 0.0);
  CHECK(state["status"]["active"] == "off");
  CHECK(get_json(*c, "/api/health")["health"] == "fault");
  // Clearing while the sensor still fails faults again at once.
  REQUIRE(post(*c, "/api/commands", R"({"clear_fault": true})")->status == 200);
  std::this_thread::sleep_for(std::chrono::milliseconds(100));
  CHECK(get_json(*c, "/api/state")["status"]["health"] == "fault");
  // Sensor back, fault cleared, the latched STOP released, a mode chosen again: the loop
  // reaches the setpoint.
  REQUIRE(post(*c, "/api/commands", R"([{"inject": {"sensor": "none"}}, {"clear_fault": true}, {"resume": true},
                                       {"mode": "pd"}])")->status == 200);
  state = wait_for_state(*c, [](const json& s) { return std::abs(s["sample"]["y"].get<double>() - 2.0) < 0.05; }, 5.0);
  CHECK(state["status"]["health"] == "running");
  CHECK(std::abs(state["sample"]["y"].get<double>() - 2.0) < 0.05);

  // A NaN reading is a fault too, never a number sent on.
  REQUIRE(post(*c, "/api/commands", R"({"inject": {"sensor": "nan"}})")->status == 200);
  state = wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "fault"; }, 2.0);
  CHECK(state["status"]["fault"]["io"] == "not_finite");
  CHECK(state["sample"]["u"] == 0.0);
  REQUIRE(post(*c, "/api/commands", R"([{"inject": {"sensor": "none"}}, {"clear_fault": true}])")->status == 200);

  // A loop stalled for 30 periods: counted as missed deadlines and a fault, and as one late
  // sample (the stall, not its deadlines).
  const json before = get_json(*c, "/api/state")["loop"];
  REQUIRE(post(*c, "/api/commands", R"({"inject": {"stall": 0.3}})")->status == 200);
  state = wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "fault"; }, 2.0);
  CHECK(state["status"]["fault"]["reason"] == "overrun");
  const int missed = state["loop"]["overruns"].get<int>() - before["overruns"].get<int>();
  const int late = state["loop"]["late_samples"].get<int>() - before["late_samples"].get<int>();
  CHECK(missed >= 29);
  CHECK(late >= 1);
  CHECK(late <= 3);  // a scheduling hiccup besides the stall may add one or two, never 29
  CHECK(state["sample"]["u"] == 0.0);
  REQUIRE(post(*c, "/api/commands", R"({"clear_fault": true})")->status == 200);
  state = wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "running"; }, 2.0);
  CHECK(state["status"]["health"] == "running");
  // Injection is refused with a clear message when it makes no sense.
  auto res = post(*c, "/api/commands", R"({"inject": {"sensor": "gremlins"}})");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["field"] == "inject.sensor");
}
