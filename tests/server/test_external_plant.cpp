// An external plant (a child process, drivers/external) in `selftune run` and `selftune serve`:
// tests/plants/ideal_motor.py, the simulator's ideal motor re-implemented in Python, against
// the built-in simulator; the plant's faults; the settings' validation.
#include <doctest/doctest.h>

#include <signal.h>

#include <chrono>
#include <cmath>
#include <fstream>
#include <thread>

#include "server/experiment.hpp"
#include "server/runner.hpp"
#include "server_process.hpp"

using namespace selftune;
using namespace selftune::testing;
using nlohmann::json;

namespace {

const std::string kSource = SELFTUNE_SOURCE_DIR;
const std::string kIdealMotor = kSource + "/tests/plants/ideal_motor.py";

json ideal_motor(const std::vector<std::string>& extra = {}) {
  json command = json::array({"python3", kIdealMotor});
  for (const auto& e : extra) command.push_back(e);
  return {{"external", {{"command", command}}}};
}

json experiment_file(const std::string& name) { return read_json_file(kSource + "/experiments/" + name + ".json", "file"); }

std::string refused(const json& document) {
  try {
    parse_experiment(document);
  } catch (const InputError& e) {
    MESSAGE(std::string(e.what()));
    return e.field();
  }
  FAIL("accepted " << document.dump());
  return "";
}

std::string write_file(const std::string& dir, const std::string& name, const json& content) {
  const std::string path = dir + "/" + name;
  std::ofstream(path) << content.dump(2);
  return path;
}

struct Recorded {
  RunSummary summary;
  std::vector<Sample> samples;
};

Recorded run(const Experiment& ex) {
  Recorded r;
  r.summary = run_experiment(ex, [&r](const Sample& s) { r.samples.push_back(s); });
  return r;
}

bool process_gone(pid_t pid) { return kill(pid, 0) != 0 && errno == ESRCH; }

/// The child's pid from the driver description: "... (pid 1234), real time, ...".
pid_t child_pid(const std::string& description) {
  const auto at = description.find("(pid ");
  REQUIRE(at != std::string::npos);
  return std::stoi(description.substr(at + 5));
}

}  // namespace

TEST_CASE("selftune run: the ideal motor as an external Python plant reproduces the built-in simulator") {
  for (const std::string name : {"adaptive-step", "paper-identification"}) {
    INFO(name);
    json document = experiment_file(name);
    const Recorded builtin = run(parse_experiment(document));
    document["plant"] = ideal_motor();
    const Recorded external = run(parse_experiment(document));
    REQUIRE_FALSE(external.summary.fault.has_value());
    REQUIRE(external.samples.size() == builtin.samples.size());
    double max_dy = 0.0, max_du = 0.0, max_dtheta = 0.0;
    for (std::size_t n = 0; n < builtin.samples.size(); ++n) {
      const Sample& a = builtin.samples[n];
      const Sample& b = external.samples[n];
      max_dy = std::max(max_dy, std::abs(a.y - b.y));
      max_du = std::max(max_du, std::abs(a.u - b.u));
      for (int i = 0; i < 4; ++i) max_dtheta = std::max(max_dtheta, std::abs(a.theta[i] - b.theta[i]));
      CHECK(a.active == b.active);
    }
    MESSAGE(name << ": external vs built-in over " << builtin.samples.size() << " samples: max |dy| " << max_dy
                 << " rad, max |du| " << max_du << " V, max |d theta| " << max_dtheta);
    // The numbers cross the pipe exactly (u as %.17g, y as Python's repr), so only the
    // discretization differs: Eigen's Pade approximant against a Python Taylor series, each
    // exact to a few ulps, amplified a little by the closed loop. Measured: below 1e-13;
    // 1e-10 leaves room for another CPU or libm, and would still catch a sample's offset.
    CHECK(max_dy < 1e-10);
    CHECK(max_du < 1e-10);
    CHECK(max_dtheta < 1e-10);
    REQUIRE(external.summary.steps.size() == builtin.summary.steps.size());
    for (std::size_t i = 0; i < builtin.summary.steps.size(); ++i) {
      CHECK(external.summary.steps[i].overshoot_pct == doctest::Approx(builtin.summary.steps[i].overshoot_pct).epsilon(1e-6));
      CHECK(external.summary.steps[i].settling_time == builtin.summary.steps[i].settling_time);
    }
    CHECK(external.summary.converged_at == builtin.summary.converged_at);
    // The true parameters of an external plant are unknown: the summary does not invent them.
    const json summary = to_json(external.summary);
    CHECK(summary["true_parameters"].is_null());
    CHECK(summary["final_relative_error"].is_null());
    for (const auto& episode : summary["identification"]) {
      CHECK(episode.contains("t_start"));
      CHECK_FALSE(episode.contains("within_5pct"));
      CHECK_FALSE(episode.contains("final_relative_error"));
    }
    CHECK_FALSE(external.summary.final_relative_error_below(1.0));
    CHECK(to_json(builtin.summary)["true_parameters"].is_object());
  }
}

TEST_CASE("the documented example plant runs the shipped external experiment like the simulator") {
  // docs/external-plant.md: from the repository root, the relative command path works.
  const auto [status, out] = run_selftune_under("cd " + kSource + " &&", "run experiments/external-adaptive-step.json");
  REQUIRE_MESSAGE(status == 0, out);
  const json summary = json::parse(out);
  MESSAGE("experiments/external-adaptive-step.json: " << summary["steps"].dump() << " " << summary["final_estimates"].dump());
  CHECK(summary["samples"] == 1001);
  CHECK(summary["final_mode"] == "adaptive");
  CHECK(summary["true_parameters"].is_null());
  REQUIRE(summary["steps"].size() == 3);
  for (std::size_t i = 1; i < 3; ++i) {  // the adaptive steps, as on the simulator: 0.15 %, 1.2 s
    CHECK(summary["steps"][i]["overshoot_pct"].get<double>() < 1.0);
    CHECK(summary["steps"][i]["settling_time"].get<double>() < 1.5);
  }
}

TEST_CASE("selftune run with an external plant: faults end the run with exit 1 and say why") {
  const std::string dir = make_temp_dir("selftune-external-run");
  json document = experiment_file("adaptive-step");
  struct Case {
    std::vector<std::string> args;
    std::string reason;
    std::string needle;
  };
  const std::vector<Case> cases = {
      {{"--fault", "exit", "--after", "100"}, "sensor_read", "closed its stdout (EOF): it has exited or crashed [EPIPE]; it exited with status 3"},
      {{"--fault", "garbage", "--after", "100"}, "sensor_read", "printed \"hello\": not a number [EBADMSG]"},
      {{"--fault", "nan", "--after", "100"}, "sensor_read", "printed \"nan\": not a finite number"},
      {{"--fault", "trailing", "--after", "100"}, "sensor_read", "rad\": not a number"},
      {{"--fault", "long", "--after", "100"}, "sensor_read", "longer than 128 characters [EMSGSIZE]"},
  };
  for (const auto& c : cases) {
    INFO(c.args[1]);
    document["plant"] = ideal_motor(c.args);
    const std::string path = write_file(dir, "fault.json", document);
    const auto [status, out] = run_selftune("run " + path + " --csv " + dir + "/fault.csv");
    MESSAGE(c.args[1] << ": " << out.substr(out.rfind("selftune run:")));
    CHECK(status == 1);
    CHECK_MESSAGE(out.find(c.needle) != std::string::npos, out);
    const json summary = json::parse(out.substr(0, out.rfind("selftune run:")));
    CHECK(summary["fault"]["reason"] == c.reason);
    CHECK(summary["fault"]["sample"] == 100);
    CHECK(summary["samples"] == 100);
    CHECK(csv_rows(read_file(dir + "/fault.csv")).size() == 100);  // the CSV holds the samples before the fault
  }
  // A safety fault first holds the child at 0 V, the run goes on; the child's failure then ends
  // it, and the summary names both, the safety fault as the first.
  const json runaway = {{"duration", 10},
                        {"setpoint", 1},
                        {"pd", {{"kp", -0.5}, {"kd", -2.5}, {"alpha", 0.1}}},
                        {"supervisor", {{"gain_sign", -1}}},
                        {"safety", {{"position_min", -5}}},
                        {"plant", ideal_motor({"--fault", "exit", "--after", "100"})}};
  {
    const auto [status, out] = run_selftune("run " + write_file(dir, "runaway.json", runaway));
    CHECK(status == 1);
    const json summary = json::parse(out.substr(0, out.rfind("selftune run:")));
    CHECK(summary["fault"]["reason"] == "soft_limit");
    CHECK(summary["fault"]["sample"] == 9);  // as on the built-in simulator (tests/server/test_cli.cpp)
    CHECK(summary["samples"] == 100);
    const std::string detail = summary["fault"]["detail"];
    CHECK_MESSAGE(detail.find("; then a sensor_read fault at sample 100 ended the run: ") != std::string::npos, detail);
    CHECK_MESSAGE(detail.find("[EPIPE]") != std::string::npos, detail);
  }

  // A child that stops answering: the run waits plant.external.timeout, not forever.
  document["plant"] = ideal_motor({"--fault", "silent", "--after", "10"});
  document["plant"]["external"]["timeout"] = 2;  // time enough for python3 to start on a loaded machine
  const auto start = std::chrono::steady_clock::now();
  const auto [status, out] = run_selftune("run " + write_file(dir, "silent.json", document));
  const double took = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  CHECK(status == 1);
  CHECK_MESSAGE(out.find("printed no line within 2 s [ETIME]") != std::string::npos, out);
  CHECK(took < 10.0);
}

TEST_CASE("selftune run with an external plant: start-up refusals exit 2") {
  const std::string dir = make_temp_dir("selftune-external-start");
  json document = experiment_file("adaptive-step");
  document["plant"] = {{"external", {{"command", {"selftune-no-such-plant-program"}}}}};
  auto [status, out] = run_selftune("run " + write_file(dir, "missing.json", document));
  MESSAGE(out);
  CHECK(status == 2);
  CHECK(out.find("plant.external.command[0]: cannot run \"selftune-no-such-plant-program\": No such file or directory") !=
        std::string::npos);
  document["plant"] = ideal_motor({"--fault", "exit", "--after", "0"});
  std::tie(status, out) = run_selftune("run " + write_file(dir, "early.json", document));
  CHECK(status == 2);
  CHECK(out.find("exited before printing its first measurement y(0) (exited with status 3)") != std::string::npos);
  // The CSV header records the plant as it was given.
  document["plant"] = ideal_motor();
  document["duration"] = 1;
  document["events"] = json::array();
  std::tie(status, out) = run_selftune("run " + write_file(dir, "ok.json", document) + " --csv " + dir + "/ok.csv");
  CHECK_MESSAGE(status == 0, out);
  CHECK(read_file(dir + "/ok.csv").find("# plant: {\"external\":{\"command\":[\"python3\"") != std::string::npos);
}

TEST_CASE("plant.external in an experiment: every field checked, plant commands refused") {
  json document = experiment_file("adaptive-step");
  auto with_plant = [&](const json& plant) {
    json d = document;
    d["plant"] = plant;
    return d;
  };
  CHECK_NOTHROW(parse_experiment(with_plant(ideal_motor())));
  const Experiment ex = parse_experiment(with_plant({{"external", {{"command", {"python3", "x.py"}}, {"timeout", 2}}}}));
  REQUIRE(ex.external.has_value());
  CHECK(ex.external->command == std::vector<std::string>{"python3", "x.py"});
  CHECK(ex.external->timeout_s == 2.0);

  CHECK(refused(with_plant({{"external", {{"command", "python3 x.py"}}}})) == "plant.external.command");
  CHECK(refused(with_plant({{"external", {{"command", json::array()}}}})) == "plant.external.command");
  CHECK(refused(with_plant({{"external", {{"command", {"python3", 3}}}}})) == "plant.external.command[1]");
  CHECK(refused(with_plant({{"external", {{"command", {"python3", ""}}}}})) == "plant.external.command[1]");
  CHECK(refused(with_plant({{"external", json::object()}})) == "plant.external.command");
  CHECK(refused(with_plant({{"external", {{"command", {"x"}}, {"cmd", {"x"}}}}})) == "plant.external.cmd");
  CHECK(refused(with_plant({{"external", {{"command", {"x"}}, {"timeout", 0}}}})) == "plant.external.timeout");
  CHECK(refused(with_plant({{"external", {{"command", {"x"}}, {"timeout", "5"}}}})) == "plant.external.timeout");
  CHECK(refused(with_plant({{"external", "python3 x.py"}})) == "plant.external");
  CHECK(refused(with_plant({{"external", {{"command", {"x"}}}}, {"noise_std", 0.01}})) == "plant.noise_std");
  // An experiment that patches the simulated plant cannot run on an external one.
  json change = experiment_file("inertia-change");
  change["plant"] = ideal_motor();
  std::size_t plant_event = 0;
  while (!change["events"][plant_event].contains("plant")) ++plant_event;
  CHECK(refused(change) == "events[" + std::to_string(plant_event) + "].plant");
  json array_event = document;
  array_event["plant"] = ideal_motor();
  array_event["events"].push_back({{"t", 1}, {"setpoint", 1.0}, {"plant", {{"load_torque", 0.01}}}});
  const std::string field = refused(array_event);
  CHECK(field.find("].plant") != std::string::npos);
}

// ---- selftune serve --driver external ----

namespace {

std::unique_ptr<ServerProcess> serve_external(const std::string& dir, const json& plant, double period = 0.02,
                                              const json& loop = {{"mode", "pd"}, {"setpoint", 1.0}}) {
  json config = loop;
  config["plant"] = plant;
  const std::string path = write_file(dir, "config.json", config);
  return std::make_unique<ServerProcess>(std::vector<std::string>{"--driver", "external", "--config", path, "--period",
                                                                  std::to_string(period), "--no-realtime"});
}

}  // namespace

TEST_CASE("serve --driver external: the Python motor is the plant in real time, simulator commands are refused") {
  const std::string dir = make_temp_dir("selftune-external-serve");
  auto server = serve_external(dir, ideal_motor());
  auto c = server->client();
  const json health = get_json(*c, "/api/health");
  MESSAGE("driver: " << health["driver_description"]);
  CHECK(health["driver"] == "external");
  CHECK(health["driver_description"].get<std::string>().find("ideal_motor.py") != std::string::npos);
  const pid_t child = child_pid(health["driver_description"]);
  CHECK_FALSE(process_gone(child));
  // PD takes the motor to the setpoint, as on the simulator.
  const json state = wait_for_state(*c, [](const json& s) { return std::abs(s["sample"]["y"].get<double>() - 1.0) < 0.05; }, 20);
  MESSAGE("y after PD towards 1 rad: " << state["sample"]["y"] << " at t = " << state["sample"]["t"]);
  CHECK(std::abs(state["sample"]["y"].get<double>() - 1.0) < 0.05);
  CHECK(state["status"]["health"] == "running");
  CHECK_FALSE(state.contains("true_parameters"));  // unknown for an external plant
  // Simulator-only commands name their field.
  auto res = c->Post("/api/commands", R"({"plant": {"Jm": 0.0038}})", "application/json");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["field"] == "plant");
  res = c->Post("/api/commands", R"({"inject": {"sensor": "nan"}})", "application/json");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["field"] == "inject");
  // The end: the motor stops, the child's stdin closes, it exits and is reaped.
  const auto [status, seconds] = server->stop(SIGTERM);
  CHECK(status == 0);
  MESSAGE("server stopped in " << seconds << " s");
  CHECK(process_gone(child));
}

TEST_CASE("serve --driver external: a late, dead or confused child is a sensor_read fault at 0 V") {
  struct Case {
    std::vector<std::string> args;
    std::string io;
    std::string error;  ///< the errno name, "" for none
  };
  const std::vector<Case> cases = {
      {{"--fault", "sleep:0.5", "--after", "50"}, "io_error", "ETIME"},  // ten periods
      {{"--fault", "exit", "--after", "50"}, "io_error", "EPIPE"},
      {{"--fault", "garbage", "--after", "50"}, "io_error", "EBADMSG"},
      {{"--fault", "nan", "--after", "50"}, "not_finite", ""},
  };
  for (const auto& c : cases) {
    INFO(c.args[1]);
    const std::string dir = make_temp_dir("selftune-external-fault");
    // 0.05 s: a loaded machine must not make an earlier sample late and fault it first.
    auto server = serve_external(dir, ideal_motor(c.args), 0.05);
    auto client = server->client();
    const json state = wait_for_state(*client, [](const json& s) { return s["status"]["health"] == "fault"; }, 10);
    MESSAGE(c.args[1] << ": " << state["status"]["fault"].dump());
    REQUIRE(state["status"]["health"] == "fault");
    CHECK(state["status"]["fault"]["reason"] == "sensor_read");
    CHECK(state["status"]["fault"]["io"] == c.io);
    if (!c.error.empty()) CHECK(state["status"]["fault"]["errno"] == c.error);
    CHECK(state["sample"]["u"] == 0.0);
    CHECK(state["stopped"]["by"] == "fault: sensor_read");
    const pid_t child = child_pid(get_json(*client, "/api/health")["driver_description"]);
    CHECK(server->stop(SIGTERM).first == 0);
    CHECK(process_gone(child));
  }
}

TEST_CASE("serve --driver external: start-up refusals exit 2 with the reason") {
  const std::string dir = make_temp_dir("selftune-external-refusals");
  auto serve = [&](const std::string& driver, const json& config) {
    const std::string path = write_file(dir, "config.json", config);
    auto result = run_selftune("serve --port 0 --no-realtime --log-dir " + dir + " " + driver + " --config " + path);
    MESSAGE(result.second);
    return result;
  };
  auto [status, out] = serve("--driver external", {{"plant", {{"external", {{"command", {"selftune-no-such-plant-program"}}}}}}});
  CHECK(status == 2);
  CHECK(out.find("cannot run \"selftune-no-such-plant-program\": No such file or directory") != std::string::npos);
  std::tie(status, out) = serve("--driver external", json::object());
  CHECK(status == 2);
  CHECK(out.find("--driver external needs plant.external") != std::string::npos);
  std::tie(status, out) = serve("", {{"plant", ideal_motor()}});
  CHECK(status == 2);
  CHECK(out.find("plant.external needs --driver external") != std::string::npos);
  std::tie(status, out) = serve("--driver external", {{"plant", {{"external", {{"command", {"python3"}}, {"cmd", 1}}}}}});
  CHECK(status == 2);
  CHECK(out.find("unknown field plant.external.cmd") != std::string::npos);
  json silent = ideal_motor({"--fault", "silent", "--after", "0"});
  silent["external"]["timeout"] = 0.5;
  std::tie(status, out) = serve("--driver external", {{"plant", silent}});
  CHECK(status == 2);
  CHECK(out.find("printed no first measurement y(0) within plant.external.timeout = 0.5 s") != std::string::npos);
}

TEST_CASE("serve --driver external: SIGTERM while it waits for y(0) ends the wait, not the timeout") {
  // Found by an adversarial session: the signals serve blocks for its signal thread were held
  // until plant.external.timeout (up to an hour), with no API to send a STOP to.
  const std::string dir = make_temp_dir("selftune-external-sigterm");
  json silent = ideal_motor({"--fault", "silent", "--after", "0"});
  silent["external"]["timeout"] = 60;
  const std::string path = write_file(dir, "config.json", {{"plant", silent}});
  const std::string script = std::string(SELFTUNE_BINARY) + " serve --port 0 --no-realtime --log-dir " + dir +
                             " --driver external --config " + path + " 2> " + dir + "/err & p=$!; sleep 1; kill -TERM $p; " +
                             "wait $p; echo $? > " + dir + "/rc";
  const auto start = std::chrono::steady_clock::now();
  REQUIRE(std::system(("sh -c '" + script + "'").c_str()) == 0);
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  CHECK(seconds < 10.0);  // 1 s before the signal, the child's 1 s to exit, start-up
  std::ifstream rc_in(dir + "/rc"), err_in(dir + "/err");
  int rc = 0;
  rc_in >> rc;
  CHECK(rc == 2);
  const std::string err((std::istreambuf_iterator<char>(err_in)), std::istreambuf_iterator<char>());
  MESSAGE(err);
  CHECK(err.find("was not waited for: SIGTERM arrived") != std::string::npos);
}

namespace {

/// A plant that writes its pid (and a grandchild's, if `grandchild`) to `dir`, answers every
/// u with 0 after `delay` s, and on EOF and SIGTERM either exits or ignores both.
json pid_writing_plant(const std::string& dir, bool ignore_eof, bool grandchild = false, double delay = 0.0) {
  std::string program = "import os, signal, sys, time\n";
  if (ignore_eof) program += "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n";
  if (grandchild) {
    program += "g = os.fork()\n"
               "if g == 0:\n  os.close(0); os.close(1); time.sleep(120); os._exit(0)\n"
               "open('" + dir + "/grandchild.pid', 'w').write(str(g))\n";
  }
  program += "open('" + dir + "/child.pid', 'w').write(str(os.getpid()))\n"
             "print(0.0, flush=True)\n"
             "for line in sys.stdin:\n  time.sleep(" + std::to_string(delay) + "); print(0.0, flush=True)\n";
  if (ignore_eof) program += "while True: time.sleep(10)\n";
  return {{"external", {{"command", {"python3", "-c", program}}}}};
}

pid_t read_pid(const std::string& path) {
  std::ifstream in(path);
  pid_t pid = -1;
  in >> pid;
  return pid;
}

/// Waits up to `seconds` for `pid` to be gone: not running, not a zombie.
bool gone_within(pid_t pid, double seconds) {
  const auto until = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  while (std::chrono::steady_clock::now() < until) {
    if (process_gone(pid)) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  return process_gone(pid);
}

}  // namespace

TEST_CASE("external plant: kill -9 of selftune run or serve: the guard ends a child that ignores EOF 1 s later") {
  // Found by an adversarial session: such a child stayed forever under init, holding its u.
  for (const std::string mode : {"run", "serve"}) {
    INFO(mode);
    const std::string dir = make_temp_dir("selftune-external-kill9");
    const json plant = pid_writing_plant(dir, true, false, 0.01);
    std::string command;
    if (mode == "run") {
      command = std::string(SELFTUNE_BINARY) + " run " + write_file(dir, "x.json", {{"duration", 1000}, {"plant", plant}});
    } else {
      command = std::string(SELFTUNE_BINARY) + " serve --port 0 --no-realtime --log-dir " + dir +
                " --driver external --config " + write_file(dir, "config.json", {{"plant", plant}});
    }
    // Until the child has written its pid (python3 starts slowly on a loaded machine), then kill -9.
    const std::string script = command + " > /dev/null 2>&1 & p=$!; i=0; while [ ! -s " + dir +
                               "/child.pid ] && [ $i -lt 200 ]; do sleep 0.05; i=$((i+1)); done; sleep 0.3; kill -9 $p; wait $p";
    std::system(("sh -c '" + script + "'").c_str());
    const pid_t child = read_pid(dir + "/child.pid");
    REQUIRE(child > 0);
    const auto killed = std::chrono::steady_clock::now();
    CHECK(gone_within(child, 5.0));
    const double took = std::chrono::duration<double>(std::chrono::steady_clock::now() - killed).count();
    MESSAGE(mode << ": the child ignoring EOF was gone " << took << " s after selftune was killed");
    CHECK(took >= 0.5);  // the guard gave it the grace first
    if (!process_gone(child)) kill(child, SIGKILL);
  }
}

TEST_CASE("external plant: a grandchild in the child's process group does not outlive selftune run") {
  const std::string dir = make_temp_dir("selftune-external-grandchild");
  const json experiment = {{"duration", 0.5}, {"plant", pid_writing_plant(dir, false, true)}};
  const auto [status, out] = run_selftune("run " + write_file(dir, "g.json", experiment));
  CHECK_MESSAGE(status == 0, out);
  const pid_t grandchild = read_pid(dir + "/grandchild.pid");
  REQUIRE(grandchild > 0);
  CHECK(gone_within(grandchild, 3.0));  // SIGKILLed with the group; init reaps it
  if (!process_gone(grandchild)) kill(grandchild, SIGKILL);
}

TEST_CASE("selftune run: SIGINT while it waits for y(0) ends the wait at once and ends the child") {
  // Found by an adversarial session: the run waited the whole timeout, or died and left the child.
  const std::string dir = make_temp_dir("selftune-external-sigint");
  const std::string program = "import os, time\nopen('" + dir + "/child.pid', 'w').write(str(os.getpid()))\ntime.sleep(120)\n";
  const json experiment = {{"duration", 5}, {"plant", {{"external", {{"command", {"python3", "-c", program}}, {"timeout", 60}}}}}};
  const std::string script = std::string(SELFTUNE_BINARY) + " run " + write_file(dir, "s.json", experiment) + " 2> " + dir +
                             "/err & p=$!; i=0; while [ ! -s " + dir +
                             "/child.pid ] && [ $i -lt 200 ]; do sleep 0.05; i=$((i+1)); done; kill -INT $p; wait $p; echo $? > " +
                             dir + "/rc";
  const auto start = std::chrono::steady_clock::now();
  REQUIRE(std::system(("sh -c '" + script + "'").c_str()) == 0);
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  CHECK(seconds < 15.0);  // python3's start, the 1 s grace: not the 60 s timeout
  CHECK(read_pid(dir + "/rc") == 2);
  const std::string err = read_file(dir + "/err");
  MESSAGE(err);
  CHECK(err.find("was not waited for: SIGINT arrived") != std::string::npos);
  const pid_t child = read_pid(dir + "/child.pid");
  REQUIRE(child > 0);
  CHECK(gone_within(child, 2.0));
  if (!process_gone(child)) kill(child, SIGKILL);
}

TEST_CASE("serve --driver external: a child that exits is reaped at once, its exit status in the fault") {
  // Found by an adversarial session: it stayed a zombie until the server stopped.
  const std::string dir = make_temp_dir("selftune-external-reap");
  auto server = serve_external(dir, ideal_motor({"--fault", "exit", "--after", "50"}), 0.05);
  auto client = server->client();
  const pid_t child = child_pid(get_json(*client, "/api/health")["driver_description"]);
  const json state = wait_for_state(*client, [](const json& s) { return s["status"]["fault"].contains("plant_exit"); }, 15);
  MESSAGE(state["status"]["fault"].dump());
  CHECK(state["status"]["fault"]["errno"] == "EPIPE");
  CHECK(state["status"]["fault"]["plant_exit"] == "the external plant exited with status 3");
  CHECK(process_gone(child));  // reaped while the server runs: no zombie
  CHECK(server->stop(SIGTERM).first == 0);
}
