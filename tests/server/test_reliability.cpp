// Reliability, safety and security of `selftune serve`: malformed input refused, injected
// faults survived, load held, nothing lost, a killed server's logs still valid.
#include <doctest/doctest.h>
#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>

#include <atomic>
#include <fstream>
#include <sstream>

#include "server_process.hpp"

using namespace selftune::testing;
using nlohmann::json;

namespace {

int post_status(httplib::Client& c, const std::string& path, const std::string& body) {
  auto res = c.Post(path, body, "application/json");
  REQUIRE(res);
  return res->status;
}

}  // namespace

TEST_CASE("more than 100 malformed requests: each a clear 4xx, none changes the state") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--token", "tok-en-12"});
  auto c = server.client();
  const httplib::Headers auth = {{"Authorization", "Bearer tok-en-12"}};
  const json before = get_json(*c, "/api/config");

  std::vector<std::string> bodies = {"", " ", "{", "}", "[", "nul", "{\"a\":}", "{'setpoint': 1}", "\x01\x02\x03",
                                     "{\"setpoint\": 1,}", "[1,2", "\"setpoint\"", "true", "null", "1e999", "NaN",
                                     "{\"setpoint\": NaN}", "{\"setpoint\": Infinity}", "{\"setpoint\": -Infinity}",
                                     "{\"setpoint\": 0x10}", "{\"setpoint\": 1e400}", "{\"setpoint\": -1e400}",
                                     std::string(100, '['), "{\"a\": \"\xff\xfe\"}"};
  // Every field: wrong type, out of range, non-finite-looking, unknown neighbour.
  const std::vector<std::pair<std::string, std::vector<std::string>>> fields = {
      {"setpoint", {"\"1\"", "true", "[]", "{}", "1e300", "-1e5", "null"}},
      {"mode", {"1", "\"manual\"", "\"\"", "null", "[\"pd\"]"}},
      {"identification", {"1", "\"true\"", "null"}},
      {"voltage_limit", {"0", "-1", "1e9", "\"10\""}},
      {"sample_time", {"0.02", "\"0.01\""}},
  };
  for (const auto& [key, values] : fields) {
    for (const auto& v : values) bodies.push_back("{\"" + key + "\": " + v + "}");
  }
  const std::vector<std::pair<std::string, std::vector<std::string>>> sections = {
      {"estimator", {"{\"lambda\": 0}", "{\"lambda\": 1.01}", "{\"lambda\": \"x\"}", "{\"delta\": -1}", "{\"order\": 3}",
                     "{\"forgetting\": \"none\"}", "{\"theta0\": [1]}", "{\"theta0\": \"zero\"}", "{\"theta0\": [1,2,3,null]}",
                     "{\"trace_bound_factor\": 0}", "{\"freeze_after\": 0}", "{\"freeze_after\": 2.5}",
                     "{\"excitation_window\": -1}", "{\"resume_factor\": 0.5}", "{\"lamda\": 0.9}", "3",
                     "{\"method\": \"ls\"}", "{\"method\": \"iv\", \"forgetting\": \"directional\"}",
                     "{\"iv_prefilter\": -1}"}},
      {"prbs", {"{\"bits\": 1}", "{\"bits\": 17}", "{\"bits\": 5.5}", "{\"amplitude\": -0.1}", "{\"amplitude\": 1e9}",
                "{\"seed\": -1}", "{\"seed\": 99999}", "{\"divider\": 0}", "{\"enabled\": 1}", "{\"enable\": true}", "[]"}},
      {"pd", {"{\"kp\": \"a\"}", "{\"kd\": 1e9}", "{\"alpha\": 1}", "{\"alpha\": -0.5}", "{\"ki\": 1}", "null"}},
      {"pole_placement", {"{\"zeta\": 0}", "{\"zeta\": 11}", "{\"wn\": 0}", "{\"wn\": 400}", "{\"form\": \"3dof\"}",
                          "{\"form\": 2}", "{\"min_rcond\": -1}", "{\"poles\": []}"}},
      {"supervisor", {"{\"gain_sign\": 0}", "{\"gain_sign\": \"+\"}", "{\"converge_window\": -5}",
                      "{\"converge_tolerance\": 0}", "{\"converge_tolerance\": 2}", "{\"converge_max_std\": -1}"}},
      {"safety", {"{\"position_min\": 5, \"position_max\": 1}", "{\"position_max\": -1}", "{\"max_rate\": -1}",
                  "{\"stuck_after\": -1}", "{\"stuck_after\": 1e9}"}},
      {"plant", {"{\"Jm\": 0}", "{\"Jm\": -1}", "{\"La\": \"1\"}", "{\"motor\": {\"Xx\": 1}}", "{\"noise_std\": -1}",
                 "{\"voltage_limit\": 0}", "{\"seed\": -3}", "{\"seed\": 1.5}", "{\"load_torque\": 1e9}"}},
      {"inject", {"{\"sensor\": \"gremlin\"}", "{\"stall\": 0}", "{\"stall\": 100}", "{\"what\": 1}", "[]"}},
  };
  for (const auto& [key, values] : sections) {
    for (const auto& v : values) bodies.push_back("{\"" + key + "\": " + v + "}");
  }
  bodies.push_back("[{\"setpoint\": 1}, {\"setpoint\": \"2\"}]");
  bodies.push_back("[{\"setpoint\": 1}, 7]");
  bodies.push_back("[]");
  bodies.push_back("{}");
  bodies.push_back("{\"clear_fault\": 1}");
  bodies.push_back("{\"reset_estimator\": \"yes\"}");

  int refused = 0;
  for (const auto& body : bodies) {
    auto res = c->Post("/api/commands", auth, body, "application/json");
    REQUIRE(res);
    INFO("POST /api/commands " << body << " -> " << res->status << " " << res->body);
    CHECK(res->status == 400);
    CHECK(json::parse(res->body)["error"].get<std::string>().size() > 5);
    refused += res->status == 400;
  }
  // Requests that are malformed in other ways than their JSON.
  struct Other {
    std::string method, path, body;
    bool authorized;
    int status;
  };
  const std::string big(70 * 1024, ' ');
  const std::vector<Other> others = {
      {"POST", "/api/commands", "{\"setpoint\": 1}", false, 401},
      {"PATCH", "/api/config", "{\"setpoint\": 1}", false, 401},
      {"POST", "/api/runs", "{\"kind\": \"step\", \"to\": 1}", false, 401},
      {"POST", "/api/commands", "{\"setpoint\": 1" + big + "}", true, 413},
      {"PATCH", "/api/config", "{\"estimator\": {\"order\": 3}}", true, 400},
      {"PATCH", "/api/config", "{\"reset_estimator\": true}", true, 400},
      {"PATCH", "/api/config", "[{\"setpoint\": 1}]", true, 400},
      {"POST", "/api/runs", "{}", true, 400},
      {"POST", "/api/runs", "{\"kind\": \"step\"}", true, 400},
      {"POST", "/api/runs", "{\"kind\": \"step\", \"to\": \"1\"}", true, 400},
      {"POST", "/api/runs", "{\"kind\": \"step\", \"to\": 1, \"duration\": 0}", true, 400},
      {"POST", "/api/runs", "{\"kind\": \"step\", \"to\": 1, \"duration\": 1e9}", true, 400},
      {"POST", "/api/runs", "{\"kind\": \"prbs\", \"to\": 1}", true, 400},
      {"POST", "/api/runs", "{\"kind\": \"record\", \"commands\": {\"setpoint\": \"x\"}}", true, 400},
      {"POST", "/api/runs", "{\"kind\": 5}", true, 400},
      {"GET", "/api/commands", "", true, 405},
      {"PUT", "/api/config", "{}", true, 405},
      {"DELETE", "/api/runs", "", true, 405},
      {"POST", "/api/state", "{}", true, 405},
      {"POST", "/metrics", "{}", true, 405},
      {"GET", "/api/runs/0", "", true, 404},
      {"GET", "/api/runs/-1", "", true, 404},
      {"GET", "/api/runs/99999999999", "", true, 404},
      {"GET", "/api/runs/1/log.csv", "", true, 404},
      {"GET", "/api/runs/1/../../../etc/passwd", "", true, 404},
      {"GET", "/api/runs/..%2f..%2fetc%2fpasswd/log.csv", "", true, 404},
      {"GET", "/api/v2/state", "", true, 404},
      {"GET", "/../etc/passwd", "", true, 400},
      {"GET", "/%2e%2e/%2e%2e/etc/passwd", "", true, 400},
      {"GET", "/js/../../CMakeLists.txt", "", true, 400},
  };
  for (const auto& o : others) {
    httplib::Headers headers;
    if (o.authorized) headers = auth;
    auto send = [&]() -> httplib::Result {
      if (o.method == "GET") return c->Get(o.path, headers);
      if (o.method == "POST") return c->Post(o.path, headers, o.body, "application/json");
      if (o.method == "PATCH") return c->Patch(o.path, headers, o.body, "application/json");
      if (o.method == "PUT") return c->Put(o.path, headers, o.body, "application/json");
      return c->Delete(o.path, headers);
    };
    const httplib::Result res = send();
    REQUIRE(res);
    INFO(o.method << " " << o.path << " -> " << res->status);
    CHECK((res->status == o.status || (o.status == 400 && res->status == 404)));
    CHECK(res->status >= 400);
    CHECK(res->status < 500);
    CHECK(res->body.find("root:") == std::string::npos);
    refused += res->status >= 400 && res->status < 500;
  }
  const int total = static_cast<int>(bodies.size() + others.size());
  MESSAGE("malformed requests tried: " << total << ", refused with 4xx: " << refused);
  CHECK(total >= 100);
  CHECK(refused == total);
  CHECK(get_json(*c, "/api/config") == before);
  CHECK(get_json(*c, "/api/runs").empty());
  CHECK(get_json(*c, "/api/state")["status"]["health"] == "running");
  // No CORS by default: a browser on another origin cannot read the API.
  auto res = c->Get("/api/state", {{"Origin", "http://evil.example"}});
  CHECK(res->get_header_value("Access-Control-Allow-Origin").empty());
}

TEST_CASE("injected faults: 0 V within one sample, reported, logged, recovered on command") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--max-overruns", "3"});
  auto c = server.client();
  REQUIRE(post_status(*c, "/api/commands", R"({"setpoint": 1.0, "mode": "auto", "identification": true,
                                             "prbs": {"enabled": true}, "safety": {"position_min": -10, "position_max": 10,
                                             "max_rate": 200, "stuck_after": 0.05}})") == 200);
  auto start = c->Post("/api/runs", R"({"kind": "record", "duration": 40})", "application/json");
  REQUIRE(start->status == 201);
  const int id = json::parse(start->body)["id"];

  struct Fault {
    std::string inject;   ///< the command that causes it
    std::string reason;   ///< the expected fault reason
    std::string restore;  ///< the command that removes the cause
  };
  const std::vector<Fault> faults = {
      {R"({"inject": {"sensor": "read_error"}})", "sensor_read", R"({"inject": {"sensor": "none"}})"},
      {R"({"inject": {"sensor": "nan"}})", "sensor_read", R"({"inject": {"sensor": "none"}})"},
      {R"({"inject": {"sensor": "out_of_range"}})", "sensor_read", R"({"inject": {"sensor": "none"}})"},
      // A noise burst: 2 rad of noise makes readings jump faster than 200 rad/s allows.
      {R"({"plant": {"noise_std": 2.0}})", "sensor_jump", R"({"plant": {"noise_std": 0.0}})"},
      // Stuck sensor: a stiff PD drives the output to saturation and the reading never moves.
      {R"([{"inject": {"sensor": "stuck"}}, {"mode": "pd"}, {"pd": {"kp": 10}}, {"setpoint": 2.5}])", "sensor_stuck",
       R"([{"inject": {"sensor": "none"}}, {"pd": {"kp": 0.5}}, {"setpoint": 1.0}])"},
      // A load that drags the motor (negative: a positive load opposes positive motion) past the soft limit.
      {R"([{"mode": "off"}, {"plant": {"load_torque": 0.05}}])", "soft_limit",
       R"([{"plant": {"load_torque": 0.0, "initial_angle": 0.0}}])"},
      {R"({"inject": {"stall": 0.2}})", "overrun", "[]"},
  };
  int survived = 0;
  for (const auto& f : faults) {
    INFO("fault " << f.reason << " from " << f.inject);
    REQUIRE(post_status(*c, "/api/commands", f.inject) == 200);
    json state = wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "fault"; }, 10.0);
    REQUIRE(state["status"]["health"] == "fault");
    CHECK(state["status"]["fault"]["reason"] == f.reason);
    CHECK(state["sample"]["u"] == 0.0);
    if (f.restore != "[]") REQUIRE(post_status(*c, "/api/commands", f.restore) == 200);
    if (f.reason == "soft_limit") {
      // Bring the simulated motor back inside the limits before clearing.
      REQUIRE(post_status(*c, "/api/commands", R"({"plant": {"load_torque": -0.05}})") == 200);
      const json back = wait_for_state(*c, [](const json& s) { return s["sample"]["y"].get<double>() > -8.0; }, 10.0);
      REQUIRE(back["sample"]["y"].get<double>() > -8.0);
      REQUIRE(post_status(*c, "/api/commands", R"({"plant": {"load_torque": 0.0}})") == 200);
    }
    // The fault latched a STOP: no mode may be set until an explicit resume.
    CHECK(state["stopped"]["by"] == "fault: " + f.reason);
    CHECK(post_status(*c, "/api/commands", R"({"mode": "auto"})") == 409);
    REQUIRE(post_status(*c, "/api/commands", R"({"clear_fault": true})") == 200);
    state = wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "running"; }, 5.0);
    REQUIRE_MESSAGE(state["status"]["health"] == "running", state["status"].dump() << " y " << state["sample"]["y"]);
    // Clearing the fault does not restart the motor by itself.
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    state = get_json(*c, "/api/state");
    CHECK(state["sample"]["u"] == 0.0);
    CHECK(state["settings"]["mode"] == "off");
    REQUIRE(post_status(*c, "/api/commands", R"([{"resume": true}, {"mode": "auto"}])") == 200);
    state = wait_for_state(*c, [](const json& s) { return std::abs(s["sample"]["u"].get<double>()) > 0.0; }, 5.0);
    CHECK(std::abs(state["sample"]["u"].get<double>()) > 0.0);  // the loop drives again
    ++survived;
  }

  // An actuator weaker than the controller thinks: the output stays within its limits, no fault.
  REQUIRE(post_status(*c, "/api/commands", R"([{"plant": {"voltage_limit": 0.5}}, {"setpoint": -1.0}])") == 200);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  json state = get_json(*c, "/api/state");
  CHECK(state["status"]["health"] == "running");
  CHECK(std::abs(state["sample"]["u"].get<double>()) <= 10.0);
  REQUIRE(post_status(*c, "/api/commands", R"([{"plant": {"voltage_limit": 10}}, {"setpoint": 1.0}])") == 200);

  // An estimator driven to divergence (forgetting far too fast, noise): the output stays
  // within the voltage limit and auto mode falls back to PD whenever the estimate is invalid.
  REQUIRE(post_status(*c, "/api/commands", R"([{"plant": {"noise_std": 0.002}}, {"estimator": {"lambda": 0.05,
                                            "freeze_on_low_excitation": false}}, {"prbs": {"enabled": false}}])") == 200);
  for (int i = 0; i < 20; ++i) {
    state = get_json(*c, "/api/state");
    CHECK(std::abs(state["sample"]["u"].get<double>()) <= 10.0);
    // An invalid estimate never drives the motor: PD, or 0 V if the wild motion hit a limit.
    if (!state["status"]["estimate_valid"].get<bool>()) {
      CHECK_MESSAGE(state["status"]["active"] != "adaptive", state["status"].dump());
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  REQUIRE(post_status(*c, "/api/commands", R"([{"plant": {"noise_std": 0}}, {"estimator": {"lambda": 0.95,
                                            "freeze_on_low_excitation": true}}, {"reset_estimator": true},
                                            {"clear_fault": true}])") == 200);
  survived += 2;  // the weak actuator and the diverging estimator, contained without a fault

  // The run's log records every fault: its start, its reason, 0 V from the first sample on.
  const json run = get_json(*c, "/api/runs/" + std::to_string(id));
  REQUIRE(run["summary"].contains("faults"));
  std::vector<std::string> reasons;
  for (const auto& f : run["summary"]["faults"]) reasons.push_back(f["reason"]);
  for (const auto& f : faults) CHECK(std::find(reasons.begin(), reasons.end(), f.reason) != reasons.end());
  auto log = c->Get("/api/runs/" + std::to_string(id) + "/log.csv");
  REQUIRE(log->status == 200);
  std::vector<std::string> header;
  const auto rows = csv_rows(log->body, &header);
  const auto mode_col = std::find(header.begin(), header.end(), "mode") - header.begin();
  const auto u_col = std::find(header.begin(), header.end(), "u") - header.begin();
  int fault_rows = 0;
  for (const auto& row : rows) {
    if (row[mode_col] == "fault") {
      ++fault_rows;
      REQUIRE(row[u_col] == "0");  // every faulted sample went out at 0 V
    }
  }
  CHECK(fault_rows >= static_cast<int>(faults.size()));
  for (const auto& f : run["summary"]["faults"]) {
    // The sample at which the fault was detected goes out at 0 V and is marked; an overrun is
    // known only once its sample is out, so there it is the next one.
    const auto n = static_cast<std::size_t>(f["n"].get<std::int64_t>() - run["first_sample"].get<std::int64_t>());
    const std::size_t held = f["reason"] == "overrun" ? n + 1 : n;
    if (held < rows.size()) CHECK_MESSAGE(rows[held][mode_col] == "fault", f.dump());
  }
  MESSAGE("faults injected and survived: " << survived << " (" << faults.size() << " faulting + 2 contained)");
}

TEST_CASE("load: 1 kHz for 60 s, 50 stream clients, a request loop and a client that never reads") {
  const double seconds = 60.0;
  // A VM stall of 3 ms must not fault the loop halfway and change its work: the fault policy
  // has its own tests; this one counts the stalls.
  ServerProcess server({"--period", "0.001", "--max-overruns", "1000000"});
  auto c = server.client();
  REQUIRE(post_status(*c, "/api/commands", R"({"setpoint": 1.0, "identification": true, "prbs": {"enabled": true},
                                             "mode": "auto"})") == 200);
  auto started = c->Post("/api/runs", "{\"kind\": \"record\", \"duration\": " + std::to_string(seconds) + "}",
                         "application/json");
  REQUIRE(started->status == 201);
  const int id = json::parse(started->body)["id"];

  std::atomic<bool> stop{false};
  std::atomic<long> gaps{0}, stream_samples{0};
  std::vector<std::thread> threads;
  for (int i = 0; i < 50; ++i) {
    threads.emplace_back([&] {
      auto sc = server.client();
      std::string buffer;
      std::int64_t expected = -1;
      sc->Get("/api/stream", [&](const char* data, std::size_t length) {
        buffer.append(data, length);
        std::size_t end;
        while ((end = buffer.find("\n\n")) != std::string::npos) {
          const std::string event = buffer.substr(0, end);
          buffer.erase(0, end + 2);
          const auto n0_at = event.find("\"n0\":");
          const auto count_at = event.find("\"count\":");
          // Never throw here: an exception in a client thread would end the whole test.
          if (event.rfind("event: samples", 0) != 0 || n0_at == std::string::npos || count_at == std::string::npos) {
            continue;
          }
          const std::int64_t n0 = std::stoll(event.substr(n0_at + 5));
          const std::int64_t count = std::stoll(event.substr(count_at + 8));
          if (expected >= 0 && n0 != expected) ++gaps;
          expected = n0 + count;
          stream_samples += count;
        }
        return !stop.load();
      });
    });
  }
  threads.emplace_back([&] {  // the request loop
    auto rc = server.client();
    while (!stop.load()) rc->Get("/api/state");
  });
  // A client that sends its request and then never reads a byte.
  const int stuck = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in address{};
  address.sin_family = AF_INET;
  address.sin_port = htons(static_cast<std::uint16_t>(server.port()));
  address.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  int small = 4096;
  setsockopt(stuck, SOL_SOCKET, SO_RCVBUF, &small, sizeof small);
  REQUIRE(connect(stuck, reinterpret_cast<sockaddr*>(&address), sizeof address) == 0);
  const std::string request = "GET /api/stream HTTP/1.1\r\nHost: localhost\r\n\r\n";
  REQUIRE(send(stuck, request.data(), request.size(), 0) == static_cast<ssize_t>(request.size()));

  const json run = [&] {
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds + 20);
    json r;
    while (std::chrono::steady_clock::now() < deadline) {
      r = get_json(*c, "/api/runs/" + std::to_string(id));
      if (r["state"] == "done") break;
      std::this_thread::sleep_for(std::chrono::milliseconds(200));
    }
    return r;
  }();
  const std::string metrics = c->Get("/metrics")->body;
  stop = true;
  for (auto& t : threads) t.join();
  close(stuck);

  REQUIRE(run["state"] == "done");
  const auto log = c->Get("/api/runs/" + std::to_string(id) + "/log.csv");
  const auto rows = csv_rows(log->body);
  const auto wanted = static_cast<std::size_t>(seconds * 1000);
  const double overruns = metric(metrics, "selftune_loop_overruns_total");
  const double dropped_records = metric(metrics, "selftune_records_dropped_total");
  const double p99 = metric(metrics, "selftune_loop_jitter_seconds{quantile=\"0.99\"}");
  const double worst = metric(metrics, "selftune_loop_jitter_seconds{quantile=\"1\"}");
  const double late = metric(metrics, "selftune_loop_late_samples_total");
  MESSAGE("load test: rows " << rows.size() << " of " << wanted << ", stream gaps " << gaps.load() << ", overruns "
                             << overruns << " in " << late << " late samples, jitter p99 " << p99 * 1e6
                             << " us, max " << worst * 1e6 << " us, slow clients dropped "
                             << metric(metrics, "selftune_stream_clients_dropped_total"));
  CHECK(rows.size() == wanted);  // every sample of the run is in its log
  for (std::size_t i = 1; i < rows.size(); ++i) {
    REQUIRE(std::stod(rows[i][0]) - std::stod(rows[i - 1][0]) == doctest::Approx(0.001).epsilon(1e-6));
  }
  CHECK(dropped_records == 0);
  CHECK(gaps.load() == 0);
  CHECK(stream_samples.load() > 50L * 50000);  // every healthy client saw the whole minute
  CHECK(metric(metrics, "selftune_stream_clients_dropped_total") >= 1);  // the reader that never read
  // The target is 0 overruns and p99 under 200 us (bench/loop_timing.sh records it). On a shared
  // 2-core VM running this test's own 50 clients, kernel network work and stolen time cost a few
  // milliseconds now and then, so the test bounds what a real regression (a loop that blocks
  // on a client, a lock or the disk) would break by far: under 1 % missed, p99 under 1 ms.
  CHECK(overruns < 0.01 * static_cast<double>(wanted));
  CHECK(late <= overruns);
  CHECK(p99 < 1e-3);
  CHECK(metric(metrics, "selftune_loop_fault") == 0);
}

TEST_CASE("SIGKILL during a run: the log is valid CSV to the last flush, a new server starts cleanly") {
  const std::string dir = make_temp_dir("selftune-kill");
  int id = 0;
  std::int64_t samples_at_kill = 0;
  {
    ServerProcess server({"--period", "0.001", "--no-realtime"}, dir);
    auto c = server.client();
    auto res = c->Post("/api/runs", R"({"kind": "prbs", "duration": 120})", "application/json");
    REQUIRE(res->status == 201);
    id = json::parse(res->body)["id"];
    std::this_thread::sleep_for(std::chrono::milliseconds(2500));
    const json run = get_json(*c, "/api/runs/" + std::to_string(id));
    samples_at_kill = run["samples"].get<std::int64_t>() + 0;
    const auto [status, seconds] = server.stop(SIGKILL);
    CHECK(status == -SIGKILL);
  }
  std::ifstream in(dir + "/run-" + std::to_string(id) + "-prbs.csv");
  std::stringstream text;
  text << in.rdbuf();
  std::vector<std::string> header;
  const auto rows = csv_rows(text.str(), &header);
  REQUIRE(header.size() == 25);  // 17, the four deviations, u_applied, design, fallback, robustness
  for (const auto& row : rows) REQUIRE(row.size() == 25);  // no torn rows
  CHECK(text.str().back() == '\n');
  MESSAGE("SIGKILL: " << rows.size() << " rows on disk, " << samples_at_kill << " counted shortly before the kill");
  CHECK(static_cast<std::int64_t>(rows.size()) >= samples_at_kill - 1000);  // at most a second lost
  CHECK(rows.size() >= 1500);

  ServerProcess again({"--period", "0.01", "--no-realtime"}, dir);
  auto c = again.client();
  const json runs = get_json(*c, "/api/runs");
  REQUIRE(runs.size() == 1);
  CHECK(runs[0]["state"] == "interrupted");
  CHECK(c->Get("/api/runs/" + std::to_string(id) + "/log.csv")->status == 200);
  CHECK(c->Post("/api/runs", R"({"kind": "step", "to": 0.5, "duration": 0.2})", "application/json")->status == 201);
}

TEST_CASE("memory stays flat under serve with stream clients (60 s here, 10 minutes in bench/)") {
  // The stream's sample history grows for its first 10 minutes, then holds: fast-forwarded
  // through them first, identifying as during the measurement (estimates print longer than
  // the zeros before identification), so what is measured is the steady state.
  const std::string dir = make_temp_dir("selftune-memory");
  std::ofstream(dir + "/config.json") << R"({"setpoint": 1.0, "identification": true, "prbs": {"enabled": true}})";
  ServerProcess server({"--period", "0.001", "--no-realtime", "--fast-forward", "600", "--config", dir + "/config.json"});
  auto c = server.client();
  wait_for_state(*c, [](const json& s) { return s["sample"].is_object() && s["sample"]["t"] >= 600.0; }, 60.0);
  std::atomic<bool> stop{false};
  std::vector<std::thread> threads;
  for (int i = 0; i < 5; ++i) {
    threads.emplace_back([&, i] {
      while (!stop.load()) {  // clients come and go, three of them with the history
        auto sc = server.client();
        const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(5);
        sc->Get(i < 3 ? "/api/stream?history=1" : "/api/stream",
                [&](const char*, std::size_t) { return !stop.load() && std::chrono::steady_clock::now() < until; });
      }
    });
  }
  threads.emplace_back([&] {
    auto rc = server.client();
    while (!stop.load()) {
      rc->Get("/api/state");
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
  });
  std::this_thread::sleep_for(std::chrono::seconds(10));  // warm-up: pools, histograms, buffers
  const long first = rss_kb(server.pid());
  std::this_thread::sleep_for(std::chrono::seconds(50));
  const long last = rss_kb(server.pid());
  stop = true;
  for (auto& t : threads) t.join();
  MESSAGE("RSS after warm-up " << first << " kB, 50 s later " << last << " kB");
  CHECK(first > 0);
  CHECK(last - first < 730);  // a leak of 15 kB/s fails it
  // The history at 1 kHz holds about 25 MB (samples and their text), beside the clients'
  // partial blocks; measured 43 MB (61-65 MB, growing, before the fixed mmap threshold).
  CHECK(last < 64 * 1024);
}
