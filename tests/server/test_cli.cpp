// The selftune executable, run as a user would: output format and exit status.
#include <doctest/doctest.h>

#include <nlohmann/json.hpp>
#include <sys/wait.h>

#include <algorithm>
#include <array>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <sstream>
#include <string>
#include <vector>

using nlohmann::json;

namespace {

struct Result {
  int status;
  std::string out;  ///< stdout and stderr together
};

Result selftune(const std::string& args) {
  const std::string command = std::string(SELFTUNE_BINARY) + " " + args + " 2>&1";
  FILE* pipe = popen(command.c_str(), "r");
  REQUIRE(pipe != nullptr);
  std::string out;
  std::array<char, 4096> buffer;
  while (std::size_t n = std::fread(buffer.data(), 1, buffer.size(), pipe)) out.append(buffer.data(), n);
  const int raw = pclose(pipe);
  return {WIFEXITED(raw) ? WEXITSTATUS(raw) : -1, out};
}

std::string temp_path(const std::string& name) { return (std::filesystem::temp_directory_path() / name).string(); }

}  // namespace

TEST_CASE("selftune model --json prints the exact ZOH model") {
  const Result r = selftune("model --json");
  REQUIRE(r.status == 0);
  const json j = json::parse(r.out);
  CHECK(j["Ts"] == 0.05);
  CHECK(j["num"][0] == 0.0);
  CHECK(j["num"][1].get<double>() == doctest::Approx(0.0447534977).epsilon(1e-9));
  CHECK(j["den"][1].get<double>() == doctest::Approx(-1.80563538).epsilon(1e-8));
  CHECK(j["continuous_poles"].size() == 3);
  CHECK(j["continuous_poles"][2][0].get<double>() == doctest::Approx(-2406.81).epsilon(1e-6));
  CHECK(j["discrete_poles"][0][0] == 1.0);
  // Motor parameters in both option forms.
  const json k = json::parse(selftune("model --json --Jm=0.0038 --Ts 0.01").out);
  CHECK(k["Ts"] == 0.01);
  CHECK(k["den"][1].get<double>() != j["den"][1].get<double>());
}

TEST_CASE("selftune design --json: the reference design, both option forms, order 3") {
  for (const std::string args : {"design --model -1.806,0.8056,0.04475,0.043 --zeta 1 --wn 2 --Ts 0.05 --json",
                                 "design --model=-1.806,0.8056,0.04475,0.043 --zeta=1 --wn=2 --Ts=0.05 --json"}) {
    const Result r = selftune(args);
    REQUIRE(r.status == 0);
    const json j = json::parse(r.out);
    CHECK(j["beta0"].get<double>() == doctest::Approx(11.3645).epsilon(5e-6));
    CHECK(j["beta1"].get<double>() == doctest::Approx(-20.3995).epsilon(5e-6));
    CHECK(j["beta2"].get<double>() == doctest::Approx(9.13820).epsilon(5e-6));
    CHECK(j["alpha"].get<double>() == doctest::Approx(0.487764).epsilon(5e-6));
    CHECK(j["d"].size() == 3);
    CHECK(j["closed_loop_poles"].size() == 4);
    int at_origin = 0;
    for (const auto& p : j["closed_loop_poles"]) {
      const double mag = std::hypot(p[0].get<double>(), p[1].get<double>());
      if (mag < 1e-6) ++at_origin;
      else CHECK(mag == doctest::Approx(std::exp(-0.1)).epsilon(1e-6));
    }
    CHECK(at_origin == 2);
  }
  const Result r3 = selftune("design --model -1.80563538,0.80563538,-4e-53,0.0447535,0.0430363,5.44e-6 --zeta 0.9 --wn 4 --json");
  REQUIRE(r3.status == 0);
  const json j3 = json::parse(r3.out);
  CHECK(j3.contains("beta3"));
  CHECK(j3.contains("alpha2"));
  CHECK(j3["closed_loop_poles"].size() == 6);
}

TEST_CASE("selftune design --observer-pole: the other poles there, a lower Nyquist gain, the range named") {
  const std::string model = "design --model -1.806,0.8056,0.04475,0.043 --zeta 1 --wn 2 --json";
  const json origin = json::parse(selftune(model).out);
  const Result r = selftune(model + " --observer-pole 0.6");
  REQUIRE(r.status == 0);
  const json j = json::parse(r.out);
  CHECK(j["observer_pole"] == 0.6);
  int at_observer = 0;
  for (const auto& p : j["closed_loop_poles"]) {
    const double mag = std::hypot(p[0].get<double>(), p[1].get<double>());
    // A double root is found to about sqrt(machine epsilon) of its place.
    if (std::abs(mag - 0.6) < 1e-6) ++at_observer;
    else CHECK(mag == doctest::Approx(std::exp(-0.1)).epsilon(1e-6));
  }
  CHECK(at_observer == 2);
  // G(-1) / (2 F(-1)) of the printed coefficients.
  const auto gain = [](const json& d) {
    return std::abs((d["beta0"].get<double>() - d["beta1"].get<double>() + d["beta2"].get<double>()) /
                    (2.0 * (1.0 - d["alpha"].get<double>())));
  };
  CHECK(origin["nyquist_gain"].get<double>() == doctest::Approx(gain(origin)).epsilon(1e-12));
  CHECK(j["nyquist_gain"].get<double>() == doctest::Approx(gain(j)).epsilon(1e-12));
  CHECK(j["nyquist_gain"].get<double>() < 0.25 * origin["nyquist_gain"].get<double>());
  // T = t0 Ao: sums to T.
  CHECK(j["t"].size() == 3);
  CHECK(j["t"][0].get<double>() + j["t"][1].get<double>() + j["t"][2].get<double>() ==
        doctest::Approx(j["T"].get<double>()).epsilon(1e-12));
  const Result bad = selftune(model + " --observer-pole 0.95");
  CHECK(bad.status == 2);
  CHECK(bad.out.find("--observer-pole 0.95 must be in [0, 0.9]") != std::string::npos);
}

TEST_CASE("selftune run prints the summary and writes the CSV only when asked") {
  const std::string csv = temp_path("selftune_cli_run.csv");
  std::filesystem::remove(csv);
  const std::string experiment = std::string(SELFTUNE_SOURCE_DIR) + "/experiments/paper-identification.json";
  Result r = selftune("run " + experiment);
  REQUIRE(r.status == 0);
  CHECK(json::parse(r.out)["samples"] == 601);
  CHECK_FALSE(std::filesystem::exists(csv));
  r = selftune("run " + experiment + " --csv " + csv);
  REQUIRE(r.status == 0);
  std::ifstream in(csv);
  std::string line;
  int comments = 0, rows = 0;
  std::string header;
  while (std::getline(in, line)) {
    if (line.rfind("#", 0) == 0) ++comments;
    else if (header.empty()) header = line;
    else ++rows;
  }
  CHECK(comments >= 3);
  CHECK(header == "t,r,y,u,prbs,e,a1,a2,b1,b2,beta0,beta1,beta2,alpha,mode,ident,p_trace,a1_std,a2_std,b1_std,b2_std,u_applied,design,fallback,robustness");
  CHECK(rows == 601);
  std::filesystem::remove(csv);
}

TEST_CASE("bad arguments and experiments: a message naming the field, exit status 2") {
  const std::string bad = temp_path("selftune_cli_bad.json");
  auto expect_2 = [](const Result& r, const std::string& needle) {
    CHECK(r.status == 2);
    CHECK_MESSAGE(r.out.find(needle) != std::string::npos, r.out);
  };
  std::ofstream(bad) << R"({"estimator": {"lambda": 2}})";
  expect_2(selftune("run " + bad), "estimator.lambda");
  std::ofstream(bad) << R"({"estimator": {"lambda": 0.9}, "foo": 1})";
  expect_2(selftune("run " + bad), "unknown field foo");
  std::ofstream(bad) << R"({"events": [{"t": 1, "prbs": {"bits": 40}}]})";
  expect_2(selftune("run " + bad), "events[0].prbs.bits");
  std::ofstream(bad) << "{not json";
  expect_2(selftune("run " + bad), "malformed JSON");
  expect_2(selftune("run /nonexistent.json"), "cannot open /nonexistent.json: No such file or directory");
  // Found by an adversarial session: no reason, the API's word "body", a directory as "no header".
  expect_2(selftune("run " + std::filesystem::temp_directory_path().string()), "is a directory");
  std::ofstream(bad) << "[1, 2]";
  expect_2(selftune("run " + bad), "an experiment must be a JSON object of settings, not array");
  expect_2(selftune("run " + std::string(SELFTUNE_SOURCE_DIR) + "/experiments/adaptive-step.json --csv /nonexistent/dir/x.csv"),
           "/nonexistent/dir");
  expect_2(selftune("run"), "experiment");
  expect_2(selftune("frobnicate"), "subcommand");
  expect_2(selftune("model --Jm -1"), "Jm");
  expect_2(selftune("model --Jm abc"), "Jm");
  expect_2(selftune("model --Ts 0"), "Ts");
  expect_2(selftune("design --model 1,2,3 --zeta 1 --wn 2"), "--model");
  expect_2(selftune("design --model -1.8,0.8,x,0.04"), "not a number");
  expect_2(selftune("design --model -1.8,0.8,0.05,-0.04"), "ill-conditioned");
  // No controller, so no closed loop: order 3 with b = 0 printed the eigenvalues of a matrix of
  // NaNs as its poles (found by an adversarial session).
  for (const char* model : {"-2.9,2.8,-0.9,0,0,0", "-1.8,0.8,0.05,-0.04"}) {
    CAPTURE(model);
    const Result none = selftune(std::string("design --json --model ") + model);
    CHECK(none.status == 2);
    const auto open = none.out.find('{');  // stderr's message may come before or after
    const json design = json::parse(none.out.substr(open, none.out.rfind('}') + 1 - open));
    CHECK(design["ok"] == false);
    CHECK(design["closed_loop_poles"].is_null());
    CHECK(design["nyquist_gain"].is_null());
  }
  // An order-3 fit of the order-2 paper motor: the true model times a near-common pole-zero
  // pair at -0.654 (an adversarial session). The solve is fine; the controller has a pole at
  // 918, which the supervisor refuses, and design says so instead of ok.
  const Result cancelled =
      selftune("design --json --model -1.151713,-0.375129,0.526842,0.0447535,0.0723016,0.0281475 --zeta 0.9 --wn 4");
  CHECK(cancelled.status == 2);
  CHECK(cancelled.out.find("unstable_controller") != std::string::npos);
  {
    const auto open = cancelled.out.find('{');
    const json design = json::parse(cancelled.out.substr(open, cancelled.out.rfind('}') + 1 - open));
    CHECK(design["ok"] == true);
    CHECK(design["controller_stable"] == false);
    double largest = 0.0;
    for (const auto& p : design["controller_poles"]) largest = std::max(largest, std::hypot(p[0].get<double>(), p[1].get<double>()));
    CHECK(largest > 100.0);
  }
  expect_2(selftune("design --model -1.8,0.8,0.04,0.04 --zeta -1"), "zeta");
  expect_2(selftune("design --model -1.8,0.8,0.04,0.04 --wn 1000"), "wn");
  expect_2(selftune("design --model -1.8,0.8,0.04,0.04 --Ts nan"), "Ts");
  const Result help = selftune("--help");
  CHECK(help.status == 0);
  CHECK(help.out.find("run") != std::string::npos);
  std::filesystem::remove(bad);
}

namespace {

struct LogColumns {
  std::vector<double> y, u;
};

/// y and u of a selftune CSV log, read here independently of the replay's reader.
LogColumns read_y_u(const std::string& path) {
  std::ifstream in(path);
  std::string line;
  LogColumns columns;
  bool header = false;
  while (std::getline(in, line)) {
    if (line.rfind("#", 0) == 0) continue;
    if (!header) {
      REQUIRE(line.rfind("t,r,y,u,", 0) == 0);
      header = true;
      continue;
    }
    std::stringstream fields(line);
    std::string t, r, y, u;
    std::getline(fields, t, ',');
    std::getline(fields, r, ',');
    std::getline(fields, y, ',');
    std::getline(fields, u, ',');
    columns.y.push_back(std::stod(y));
    columns.u.push_back(std::stod(u));
  }
  return columns;
}

}  // namespace

TEST_CASE("selftune replay reproduces a run's estimates from its log, exactly, and other settings change them") {
  // The last: a rig plant whose events change friction relative to the preset, valid only
  // against the run's own plant (which replay reads from the log).
  for (const std::string name : {"experiments/paper-identification", "experiments/adaptive-step",
                                 "experiments/inertia-change", "experiments/long-run", "fuzz/corpus/experiment/rig-plant",
                                 "experiments/lab-servo-adaptive-step"}) {
    CAPTURE(name);
    const std::string csv = temp_path("selftune_replay_" + std::filesystem::path(name).filename().string() + ".csv");
    const Result run = selftune("run " + std::string(SELFTUNE_SOURCE_DIR) + "/" + name + ".json --csv " + csv);
    REQUIRE(run.status == 0);
    const json summary = json::parse(run.out);
    const Result replay = selftune("replay " + csv);
    REQUIRE_MESSAGE(replay.status == 0, replay.out);
    const json j = json::parse(replay.out);
    CHECK(j["samples"] == summary["samples"]);
    CHECK(j["max_difference_from_log"].get<double>() <= 1e-12);
    for (const auto& [key, value] : summary["final_estimates"].items()) {
      CHECK(j["final_estimates"][key].get<double>() == doctest::Approx(value.get<double>()).epsilon(1e-12));
    }
    std::filesystem::remove(csv);
  }

  const std::string csv = temp_path("selftune_replay_ident.csv");
  REQUIRE(selftune("run " + std::string(SELFTUNE_SOURCE_DIR) + "/experiments/paper-identification.json --csv " + csv).status == 0);
  const json own = json::parse(selftune("replay " + csv).out);
  CHECK(own["final_estimates_std"]["b1"].get<double>() > 0.0);
  const std::string config = temp_path("selftune_replay_lambda.json");
  std::ofstream(config) << R"({"estimator": {"lambda": 0.8}})";
  const std::string out_csv = temp_path("selftune_replay_out.csv");
  const Result other = selftune("replay " + csv + " --config " + config + " --csv " + out_csv);
  REQUIRE_MESSAGE(other.status == 0, other.out);
  const json j = json::parse(other.out);
  CHECK(j["estimator"]["lambda"] == 0.8);
  CHECK(j["max_difference_from_log"].get<double>() > 1e-3);  // a different estimator tracked differently
  CHECK(j["logged_final_estimates"] == own["final_estimates"]);
  const LogColumns replayed = read_y_u(out_csv), recorded = read_y_u(csv);
  CHECK(replayed.y == recorded.y);
  CHECK(replayed.u == recorded.u);

  // The fit, computed here from the log and the final estimates (MATLAB compare's NRMSE fit).
  const double a1 = own["final_estimates"]["a1"], a2 = own["final_estimates"]["a2"];
  const double b1 = own["final_estimates"]["b1"], b2 = own["final_estimates"]["b2"];
  const auto& y = recorded.y;
  const auto& u = recorded.u;
  double mean = 0.0;
  for (std::size_t n = 2; n < y.size(); ++n) mean += y[n];
  mean /= static_cast<double>(y.size() - 2);
  double sse_one = 0.0, sse_sim = 0.0, sst = 0.0;
  std::vector<double> sim = {y[0], y[1]};
  for (std::size_t n = 2; n < y.size(); ++n) {
    const double one = -a1 * y[n - 1] - a2 * y[n - 2] + b1 * u[n - 1] + b2 * u[n - 2];
    sim.push_back(-a1 * sim[n - 1] - a2 * sim[n - 2] + b1 * u[n - 1] + b2 * u[n - 2]);
    sse_one += (y[n] - one) * (y[n] - one);
    sse_sim += (y[n] - sim[n]) * (y[n] - sim[n]);
    sst += (y[n] - mean) * (y[n] - mean);
  }
  const double fit_one = 100.0 * (1.0 - std::sqrt(sse_one / sst)), fit_sim = 100.0 * (1.0 - std::sqrt(sse_sim / sst));
  MESSAGE("paper identification, final model: one-step fit " << fit_one << " %, simulated " << fit_sim << " %");
  CHECK(own["fit_percent"]["one_step"].get<double>() == doctest::Approx(fit_one).epsilon(1e-9));
  CHECK(own["fit_percent"]["simulated"].get<double>() == doctest::Approx(fit_sim).epsilon(1e-9));
  CHECK(fit_one > 99.0);
  std::filesystem::remove(config);
  std::filesystem::remove(out_csv);
  std::filesystem::remove(csv);
}

TEST_CASE("selftune replay reproduces runs whose actuator saturated: held updates held again, the applied voltage read") {
  // An external plant cannot say what it applied: samples at the loop's 1 V limit stay out of
  // the updates (ident 5), and replay holds the same rows, so its estimates are the run's.
  const std::string experiment = temp_path("selftune_replay_saturated.json");
  std::ofstream(experiment) << R"({"duration":12,"mode":"pd","voltage_limit":1,
    "plant":{"external":{"command":["python3",")" << SELFTUNE_SOURCE_DIR << R"(/tests/plants/ideal_motor.py"]}},
    "events":[{"t":0,"setpoint":6},{"t":1,"identification":true,"prbs":{"enabled":true}},{"t":6,"setpoint":-6}]})";
  const std::string csv = temp_path("selftune_replay_saturated.csv");
  const Result run = selftune("run " + experiment + " --csv " + csv);
  REQUIRE_MESSAGE(run.status == 0, run.out);
  const json summary = json::parse(run.out);
  MESSAGE("ident_samples " << summary["ident_samples"].dump());
  CHECK(summary["ident_samples"]["saturated"].get<int>() > 20);
  const Result replay = selftune("replay " + csv);
  REQUIRE_MESSAGE(replay.status == 0, replay.out);
  const json j = json::parse(replay.out);
  CHECK(j["max_difference_from_log"].get<double>() <= 1e-12);

  // The simulator's amplifier at 2 V under the loop's 10 V: the log's u is the command, its
  // u_applied what the regressor took, and replay reads that (it differed by 0.78 reading u).
  std::ofstream(experiment) << R"({"duration":20,"voltage_limit":10,"plant":{"voltage_limit":2},"mode":"pd",
    "events":[{"t":0,"setpoint":6,"identification":true,"prbs":{"enabled":true}},{"t":10,"setpoint":-6}]})";
  REQUIRE(selftune("run " + experiment + " --csv " + csv).status == 0);
  const json below = json::parse(selftune("replay " + csv).out);
  CHECK(below["max_difference_from_log"].get<double>() <= 1e-12);
  std::filesystem::remove(csv);
  std::filesystem::remove(experiment);
}

TEST_CASE("selftune replay: an iv run's log replays exactly (its instrument from the log's r and prbs), and an older log still reads") {
  const std::string experiment = temp_path("selftune_replay_iv.json");
  json document = json::parse(std::ifstream(std::string(SELFTUNE_SOURCE_DIR) + "/experiments/adaptive-step.json"));
  document["plant"] = {{"noise_std", 0.01}, {"seed", 3}};
  document["estimator"] = {{"method", "iv"}};
  std::ofstream(experiment) << document.dump();
  const std::string csv = temp_path("selftune_replay_iv.csv");
  const Result run = selftune("run " + experiment + " --csv " + csv);
  REQUIRE(run.status == 0);
  const json summary = json::parse(run.out);
  const json replay = json::parse(selftune("replay " + csv).out);
  CHECK(replay["estimator"]["method"] == "iv");
  CHECK(replay["max_difference_from_log"].get<double>() <= 1e-12);
  CHECK(replay["final_estimates"] == summary["final_estimates"]);
  CHECK(replay["final_estimates_std"] == summary["final_estimates_std"]);
  CHECK(summary["final_estimates_std"]["b1"].get<double>() > 0.0);

  // A log from before the deviations: no *_std columns (nor the later ones), no method in its settings.
  std::ifstream in(csv);
  const std::string old_csv = temp_path("selftune_replay_old.csv");
  std::ofstream out(old_csv);
  bool header = true;
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("# settings: ", 0) == 0) {
      json settings = json::parse(line.substr(12));
      settings["estimator"].erase("method");
      settings["estimator"].erase("iv_prefilter");
      settings["supervisor"].erase("converge_max_std");
      settings["supervisor"].erase("robust_sigmas");
      line = "# settings: " + settings.dump();
    } else if (line.rfind("#", 0) != 0) {
      // the four *_std, u_applied, design, fallback, robustness
      for (int k = 0; k < 8; ++k) line = line.substr(0, line.rfind(','));
      if (header) CHECK(line == "t,r,y,u,prbs,e,a1,a2,b1,b2,beta0,beta1,beta2,alpha,mode,ident,p_trace");
      header = false;
    }
    out << line << "\n";
  }
  out.close();
  const Result old = selftune("replay " + old_csv);
  REQUIRE_MESSAGE(old.status == 0, old.out);
  const json j = json::parse(old.out);
  CHECK(j["estimator"]["method"] == "erls");  // an old log was ERLS's
  CHECK(j["samples"] == summary["samples"]);
  CHECK(j["max_difference_from_log"].get<double>() > 1e-3);  // its estimates were IV's: ERLS differs
  for (const auto& path : {experiment, csv, old_csv}) std::filesystem::remove(path);
}

TEST_CASE("selftune replay refuses what is not a selftune log, naming the line, with exit status 2") {
  const std::string csv = temp_path("selftune_replay_good.csv");
  REQUIRE(selftune("run " + std::string(SELFTUNE_SOURCE_DIR) + "/experiments/paper-identification.json --csv " + csv).status == 0);
  std::vector<std::string> lines;
  {
    std::ifstream in(csv);
    for (std::string line; std::getline(in, line);) lines.push_back(line);
  }
  const auto write_variant = [&](const std::string& name, const std::function<void(std::vector<std::string>&)>& change) {
    std::vector<std::string> copy = lines;
    change(copy);
    const std::string path = temp_path(name);
    std::ofstream out(path);
    for (const auto& line : copy) out << line << "\n";
    return path;
  };
  const std::size_t header = static_cast<std::size_t>(
      std::find_if(lines.begin(), lines.end(), [](const std::string& l) { return l.rfind("t,", 0) == 0; }) - lines.begin());
  REQUIRE(header < 10);
  const struct {
    std::string file, expected;
    std::function<void(std::vector<std::string>&)> change;
  } cases[] = {
      {"selftune_replay_short.csv", "line 20: 24 fields, the header has 25",
       [](auto& l) { l[19] = l[19].substr(0, l[19].rfind(',')); }},
      {"selftune_replay_number.csv", "line 10 column y: \"x\" is not a number",
       [](auto& l) {
         const auto a = l[9].find(',', l[9].find(',') + 1);
         l[9] = l[9].substr(0, a + 1) + "x" + l[9].substr(l[9].find(',', a + 1));
       }},
      {"selftune_replay_nosettings.csv", "no \"# settings:\" line",
       [](auto& l) { std::erase_if(l, [](const std::string& s) { return s.rfind("# settings:", 0) == 0; }); }},
      {"selftune_replay_badsettings.csv", "settings.estimator.lambda",
       [](auto& l) {
         for (auto& s : l) {
           if (s.rfind("# settings:", 0) == 0) s.replace(s.find("\"lambda\":0.95"), 13, "\"lambda\":7");
         }
       }},
      {"selftune_replay_noheader.csv", "the header has no column u",
       [header](auto& l) { l[header].replace(l[header].find(",u,"), 3, ",v,"); }},
  };
  for (const auto& c : cases) {
    CAPTURE(c.file);
    const std::string path = write_variant(c.file, c.change);
    const Result r = selftune("replay " + path);
    CHECK(r.status == 2);
    CHECK_MESSAGE(r.out.find(c.expected) != std::string::npos, r.out);
    std::filesystem::remove(path);
  }
  const std::string config = temp_path("selftune_replay_bad_config.json");
  for (const auto& [text, field] : std::vector<std::pair<std::string, std::string>>{
           {R"({"sample_time": 0.01})", "sample_time is the log's"},
           {R"({"estimator": {"lambda": 2}})", "estimator.lambda"},
           {R"({"estimator": {"colour": 1}})", "estimator.colour"},
           {R"([1])", "must hold a JSON object of settings, not array"}}) {
    std::ofstream(config) << text;
    const Result r = selftune("replay " + csv + " --config " + config);
    CHECK(r.status == 2);
    CHECK_MESSAGE(r.out.find(field) != std::string::npos, r.out);
  }
  CHECK(selftune("replay /nonexistent/log.csv").status == 2);
  std::filesystem::remove(config);
  std::filesystem::remove(csv);
}

TEST_CASE("selftune run ends cleanly on SIGINT and SIGTERM: summary, whole log, 0 V to an external plant") {
  // Found by an adversarial session: the signal killed the run, the plant kept its last u and
  // the buffered log rows were lost.
  const std::string dir = temp_path("selftune_cli_signal");
  std::filesystem::create_directories(dir);
  const std::string plant = dir + "/plant.py";
  {
    // The ideal motor as a child that also writes every u it receives to a file.
    std::ofstream out(plant);
    out << "import os, sys\n"
           "log = open(os.environ['U_LOG'], 'w')\n"
           "y = 0.0\n"
           "print(y, flush=True)\n"
           "for line in sys.stdin:\n"
           "    u = float(line)\n"
           "    log.write(line); log.flush()\n"
           "    y += 0.001 * u\n"
           "    print(y, flush=True)\n";
  }
  const std::string experiment = dir + "/long.json";
  {
    std::ofstream out(experiment);
    out << R"({"duration": 100000, "mode": "pd", "plant": {"external": {"command": ["python3", ")" << plant
        << R"("]}}, "events": [{"t": 0, "setpoint": 1}]})";
  }
  for (const std::string signal_name : {"INT", "TERM"}) {
    CAPTURE(signal_name);
    const std::string csv = dir + "/run.csv", summary = dir + "/summary.json", ulog = dir + "/u.txt";
    std::filesystem::remove(ulog);
    // The signal once the child answers (python3 may take seconds to start on a loaded machine).
    const std::string script = "cd " + dir + " && U_LOG=" + ulog + " " + SELFTUNE_BINARY + " run " + experiment + " --csv " +
                               csv + " > " + summary + " 2>/dev/null & p=$!; i=0; while [ ! -s " + ulog +
                               " ] && [ $i -lt 300 ]; do sleep 0.1; i=$((i+1)); done; sleep 0.3; kill -" + signal_name +
                               " $p; wait $p; echo $? > " + dir + "/rc";
    REQUIRE(std::system(("sh -c '" + script + "'").c_str()) == 0);
    std::ifstream rc_in(dir + "/rc");
    int rc = 0;
    rc_in >> rc;
    CHECK(rc == (signal_name == "INT" ? 130 : 143));
    std::ifstream summary_in(summary);
    const json j = json::parse(summary_in);
    CHECK(j["interrupted"]["signal"] == "SIG" + signal_name);
    const auto samples = j["samples"].get<std::int64_t>();
    CHECK(samples > 10);
    std::ifstream csv_in(csv);
    std::int64_t rows = 0;
    for (std::string line; std::getline(csv_in, line);) rows += (!line.empty() && line[0] != '#') ? 1 : 0;
    CHECK(rows == samples + 1);  // the header and every sample run
    std::ifstream u_in(ulog);
    std::string last, line;
    while (std::getline(u_in, line)) last = line;
    CHECK(last == "0");  // the plant was left at 0 V
  }
}

TEST_CASE("inputs without end are refused, and replay does not write over the log it reads") {
  // Found by an adversarial session: `run /dev/zero` and `replay /dev/zero` grew without end,
  // and `replay LOG --csv LOG` replaced the log.
  const Result run = selftune("run /dev/zero");
  CHECK(run.status == 2);
  CHECK(run.out.find("/dev/zero is larger than 64 MiB") != std::string::npos);
  const Result replay = selftune("replay /dev/zero");
  CHECK(replay.status == 2);
  CHECK(replay.out.find("/dev/zero line 1 is longer than 64 MiB") != std::string::npos);

  const std::string csv = temp_path("selftune_replay_onto_itself.csv");
  REQUIRE(selftune("run " + std::string(SELFTUNE_SOURCE_DIR) + "/experiments/paper-identification.json --csv " + csv).status ==
          0);
  const auto size_before = std::filesystem::file_size(csv);
  const Result onto_itself = selftune("replay " + csv + " --csv " + csv);
  CHECK(onto_itself.status == 2);
  CHECK(onto_itself.out.find("is the log being replayed") != std::string::npos);
  CHECK(std::filesystem::file_size(csv) == size_before);
  CHECK(selftune("replay " + csv).status == 0);  // still a whole log
}

TEST_CASE("selftune run: a plant that fails to start leaves an earlier run's log as it was") {
  // Found by an adversarial session: the log was emptied to its header before the plant started.
  const std::string csv = temp_path("selftune_cli_kept.csv");
  REQUIRE(selftune("run " + std::string(SELFTUNE_SOURCE_DIR) + "/experiments/paper-identification.json --csv " + csv).status ==
          0);
  const auto size_before = std::filesystem::file_size(csv);
  const std::string bad = temp_path("selftune_cli_no_plant.json");
  std::ofstream(bad) << R"({"plant": {"external": {"command": ["selftune-no-such-plant-program"]}}})";
  const Result failed = selftune("run " + bad + " --csv " + csv);
  CHECK(failed.status == 2);
  CHECK(std::filesystem::file_size(csv) == size_before);
  const Result unwritable = selftune("run " + bad + " --csv /proc/selftune-no-such-dir/log.csv");
  CHECK(unwritable.status == 2);
  CHECK(unwritable.out.find("--csv /proc/selftune-no-such-dir/log.csv: cannot write") != std::string::npos);
}

namespace {

/// The named columns of a selftune CSV log, as the text written (compared exactly).
std::vector<std::vector<std::string>> read_columns(const std::string& path, const std::vector<std::string>& names) {
  std::ifstream in(path);
  std::vector<std::vector<std::string>> rows;
  std::vector<std::size_t> index;
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("#", 0) == 0) continue;
    std::vector<std::string> fields;
    std::stringstream split(line);
    for (std::string field; std::getline(split, field, ',');) fields.push_back(field);
    if (index.empty()) {
      for (const auto& name : names) {
        const auto at = std::find(fields.begin(), fields.end(), name);
        REQUIRE_MESSAGE(at != fields.end(), "no column " << name);
        index.push_back(static_cast<std::size_t>(at - fields.begin()));
      }
      continue;
    }
    std::vector<std::string> row;
    for (std::size_t i : index) row.push_back(fields.at(i));
    rows.push_back(row);
  }
  return rows;
}

}  // namespace

TEST_CASE("selftune run applies the server's safety checks: a runaway faults at the soft limit, held at 0 V") {
  // Settings of the wrong sign (gain_sign -1 and its PD on a motor that is not reversed) are
  // positive feedback: the motor runs away from r = 1 rad, downwards.
  const json runaway = {{"name", "runaway"},
                        {"duration", 5},
                        {"setpoint", 1},
                        {"pd", {{"kp", -0.5}, {"kd", -2.5}, {"alpha", 0.1}}},
                        {"supervisor", {{"gain_sign", -1}}},
                        // the runaway check would fault it first, at 0.85 s: this is about soft limits
                        {"safety", {{"runaway_after", 0}}}};
  const std::string file = temp_path("selftune_cli_runaway.json");
  const std::string free_csv = temp_path("selftune_cli_runaway_free.csv");
  const std::string csv = temp_path("selftune_cli_runaway.csv");
  const auto run = [&](const json& experiment, const std::string& log) {
    std::ofstream(file) << experiment.dump();
    return selftune("run " + file + " --csv " + log);
  };
  const auto summary_of = [](const Result& r) { return json::parse(r.out.substr(0, r.out.rfind("selftune run:"))); };

  // Without soft limits (the default limits are +-1e4 rad) nothing faults.
  const Result free = run(runaway, free_csv);
  REQUIRE_MESSAGE(free.status == 0, free.out);
  CHECK_FALSE(json::parse(free.out).contains("fault"));
  const auto free_rows = read_columns(free_csv, {"y", "u", "mode"});
  REQUIRE(free_rows.size() == 101);
  std::size_t crossing = 0;  // the first sample below -5 rad, found in the free run
  while (crossing < free_rows.size() && std::stod(free_rows[crossing][0]) >= -5.0) ++crossing;
  REQUIRE(crossing > 1);
  REQUIRE(crossing < 50);

  // With safety.position_min = -5: a soft_limit fault on that very sample, and 0 V from it on
  // for the rest of the run, as serve would hold it.
  json limited = runaway;
  limited["safety"]["position_min"] = -5;
  const Result faulted = run(limited, csv);
  CHECK(faulted.status == 1);
  const json summary = summary_of(faulted);
  REQUIRE(summary.contains("fault"));
  CHECK(summary["fault"]["reason"] == "soft_limit");
  CHECK(summary["fault"]["sample"] == crossing);
  CHECK(summary["fault"]["t"].get<double>() == doctest::Approx(0.05 * static_cast<double>(crossing)));
  const std::string detail = summary["fault"]["detail"];
  CHECK_MESSAGE(detail.find("safety.position_min") != std::string::npos, faulted.out);
  CHECK(summary["samples"] == 101);  // a safety fault holds the output; only a failed plant ends a run
  CHECK_MESSAGE(faulted.out.find("selftune run: soft_limit fault at t = ") != std::string::npos, faulted.out);
  const auto rows = read_columns(csv, {"y", "u", "mode"});
  REQUIRE(rows.size() == 101);
  for (std::size_t n = 0; n < rows.size(); ++n) {
    CAPTURE(n);
    if (n < crossing) {
      CHECK(rows[n] == free_rows[n]);
    } else {
      CHECK(rows[n][1] == "0");
      CHECK(rows[n][2] == "fault");
    }
  }
  CHECK(rows[crossing][0] == free_rows[crossing][0]);  // the faulting reading itself

  // {"clear_fault": true} in an event clears it as the command does in serve: with the cause
  // still there (y beyond the limit) the next sample faults again, the summary keeps the first.
  json persisting = limited;
  persisting["events"] = json::array({{{"t", 2}, {"clear_fault", true}}});
  const Result again = run(persisting, csv);
  CHECK(again.status == 1);
  CHECK(summary_of(again)["fault"]["sample"] == crossing);
  const auto again_rows = read_columns(csv, {"y", "u", "mode"});
  REQUIRE(again_rows.size() == 101);
  for (std::size_t n = crossing; n < again_rows.size(); ++n) CHECK(again_rows[n][2] == "fault");

  // With the limit widened and the settings' sign right in the same event, the loop drives again
  // (an experiment has no STOP latch) and brings the motor back to the setpoint.
  json recovered = limited;
  recovered["duration"] = 10;
  recovered["events"] = json::array({{{"t", 2},
                                      {"clear_fault", true},
                                      {"safety", {{"position_min", -1e4}}},
                                      {"pd", {{"kp", 0.5}, {"kd", 2.5}, {"alpha", 0.1}}},
                                      {"supervisor", {{"gain_sign", 1}}}}});
  const Result back = run(recovered, csv);
  CHECK(back.status == 1);  // it did fault
  CHECK(summary_of(back)["fault"]["sample"] == crossing);
  const auto back_rows = read_columns(csv, {"y", "u", "mode"});
  REQUIRE(back_rows.size() == 201);
  CHECK(back_rows[39][2] == "fault");
  for (std::size_t n = 40; n < back_rows.size(); ++n) CHECK(back_rows[n][2] == "pd");
  CHECK(std::stod(back_rows.back()[0]) == doctest::Approx(1.0).epsilon(1e-3));
  const Result replayed = selftune("replay " + csv);  // its log's events include the clear_fault
  REQUIRE_MESSAGE(replayed.status == 0, replayed.out);
  CHECK(json::parse(replayed.out)["samples"] == 201);

  std::ofstream(file) << R"({"events": [{"t": 1, "clear_fault": "yes"}]})";
  const Result bad = selftune("run " + file);
  CHECK(bad.status == 2);
  CHECK_MESSAGE(bad.out.find("events[0].clear_fault") != std::string::npos, bad.out);
  for (const auto& path : {file, free_csv, csv}) std::filesystem::remove(path);
}

TEST_CASE("selftune replay: one rule for non-finite values, a log cut mid-row, two settings lines") {
  // Found by an adversarial session: nan and inf gave a silent null fit, a log cut by a crash
  // was refused whole, and a second "# settings:" line silently won.
  const std::string csv = temp_path("selftune_replay_finite.csv");
  REQUIRE(selftune("run " + std::string(SELFTUNE_SOURCE_DIR) + "/experiments/paper-identification.json --csv " + csv).status == 0);
  std::vector<std::string> lines;
  {
    std::ifstream in(csv);
    for (std::string line; std::getline(in, line);) lines.push_back(line);
  }
  const std::size_t header = static_cast<std::size_t>(
      std::find_if(lines.begin(), lines.end(), [](const std::string& l) { return l.rfind("t,", 0) == 0; }) - lines.begin());
  const auto columns = [](const std::string& line) {
    std::vector<std::string> fields;
    std::stringstream in(line);
    for (std::string field; std::getline(in, field, ',');) fields.push_back(field);
    return fields;
  };
  const std::vector<std::string> names = columns(lines[header]);
  const auto column = [&](const std::string& name) {
    return static_cast<std::size_t>(std::find(names.begin(), names.end(), name) - names.begin());
  };
  const auto set = [&](std::vector<std::string>& copy, std::size_t line, const std::string& name, const std::string& value) {
    std::vector<std::string> fields = columns(copy[line]);
    fields[column(name)] = value;
    std::string joined;
    for (std::size_t i = 0; i < fields.size(); ++i) joined += (i ? "," : "") + fields[i];
    copy[line] = joined;
  };
  const auto write = [&](const std::vector<std::string>& copy, const std::string& name, bool last_newline = true) {
    const std::string path = temp_path(name);
    std::ofstream out(path);
    for (std::size_t i = 0; i < copy.size(); ++i) out << copy[i] << (i + 1 < copy.size() || last_newline ? "\n" : "");
    return path;
  };
  const json whole = json::parse(selftune("replay " + csv).out);
  const std::size_t rows = lines.size() - header - 1;
  CHECK(whole["samples"] == rows);
  CHECK_FALSE(whole.contains("fit_note"));

  // nan or inf where replay uses it: refused with the line and the column.
  for (const auto& [name, value] : std::vector<std::pair<std::string, std::string>>{
           {"y", "nan"}, {"y", "inf"}, {"u_applied", "-inf"}, {"u_applied", "nan"}, {"t", "nan"}, {"r", "inf"}}) {
    CAPTURE(name);
    CAPTURE(value);
    std::vector<std::string> copy = lines;
    set(copy, 206, name, value);
    const Result r = selftune("replay " + write(copy, "selftune_replay_nonfinite.csv"));
    CHECK(r.status == 2);
    CHECK_MESSAGE(r.out.find("line 207 column " + name + ": " + value + " is not a finite number") != std::string::npos, r.out);
  }
  // y nan in a fault row is the loop's failed reading: replayed as it ran, left out of the fit.
  {
    std::vector<std::string> copy = lines;
    set(copy, 206, "y", "nan");
    set(copy, 206, "mode", "fault");
    const Result r = selftune("replay " + write(copy, "selftune_replay_fault_row.csv"));
    CHECK_MESSAGE(r.status == 0, r.out);
    const json j = json::parse(r.out);
    CHECK(j["fault_samples"] == 1);
    CHECK(j["fit_percent"]["one_step"].is_number());
    CHECK(j["fit_percent"]["simulated"].is_number());
    // Every row a fault row: no fit, and the output says why.
    for (std::size_t i = header + 1; i < copy.size(); ++i) {
      set(copy, i, "y", "nan");
      set(copy, i, "mode", "fault");
    }
    const json all = json::parse(selftune("replay " + write(copy, "selftune_replay_fault_rows.csv")).out);
    CHECK(all["fit_percent"]["one_step"].is_null());
    CHECK(all["fit_note"].get<std::string>().find("fault rows") != std::string::npos);
  }
  // A log cut in the middle of its last row: the whole rows replay, with a warning naming the line.
  {
    std::vector<std::string> copy = lines;
    copy.back() = copy.back().substr(0, copy.back().size() / 2);
    const std::string path = write(copy, "selftune_replay_cut.csv", false);
    const Result r = selftune("replay " + path);  // stderr's warning first, then the JSON
    CHECK_MESSAGE(r.status == 0, r.out);
    REQUIRE(r.out.find('{') != std::string::npos);
    CHECK(json::parse(r.out.substr(r.out.find('{')))["samples"] == rows - 1);
    const std::string err = r.out.substr(0, r.out.find('{'));
    MESSAGE(err);
    CHECK(err.find("warning: " + path + " line " + std::to_string(copy.size())) != std::string::npos);
    CHECK(err.find("the log was cut") != std::string::npos);
    // The same cut in a middle line is still an error.
    copy = lines;
    copy[100] = copy[100].substr(0, copy[100].size() / 2);
    const Result middle = selftune("replay " + write(copy, "selftune_replay_cut_middle.csv"));
    CHECK(middle.status == 2);
    CHECK(middle.out.find("line 101:") != std::string::npos);
  }
  // Two "# settings:" lines: which is the log's is unknown.
  {
    std::vector<std::string> copy = lines;
    const auto settings = std::find_if(copy.begin(), copy.end(), [](const std::string& l) { return l.rfind("# settings:", 0) == 0; });
    copy.insert(settings + 1, *settings);
    const Result r = selftune("replay " + write(copy, "selftune_replay_two_settings.csv"));
    CHECK(r.status == 2);
    CHECK_MESSAGE(r.out.find("a second \"# settings:\" line (the first is line") != std::string::npos, r.out);
  }
  // A directory and a missing file say so.
  const Result directory = selftune("replay " + std::filesystem::temp_directory_path().string());
  CHECK(directory.status == 2);
  CHECK(directory.out.find("is a directory") != std::string::npos);
  const Result missing = selftune("replay /nonexistent/log.csv");
  CHECK(missing.out.find("cannot read /nonexistent/log.csv: No such file or directory") != std::string::npos);
}
