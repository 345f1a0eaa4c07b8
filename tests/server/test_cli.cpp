// The selftune executable, run as a user would: output format and exit status.
#include <doctest/doctest.h>

#include <nlohmann/json.hpp>
#include <sys/wait.h>

#include <array>
#include <cstdio>
#include <filesystem>
#include <fstream>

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
  CHECK(header == "t,r,y,u,prbs,e,a1,a2,b1,b2,beta0,beta1,beta2,alpha,mode,ident,p_trace");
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
  expect_2(selftune("run /nonexistent.json"), "cannot open");
  expect_2(selftune("run"), "experiment");
  expect_2(selftune("frobnicate"), "subcommand");
  expect_2(selftune("model --Jm -1"), "Jm");
  expect_2(selftune("model --Jm abc"), "Jm");
  expect_2(selftune("model --Ts 0"), "Ts");
  expect_2(selftune("design --model 1,2,3 --zeta 1 --wn 2"), "--model");
  expect_2(selftune("design --model -1.8,0.8,x,0.04"), "not a number");
  expect_2(selftune("design --model -1.8,0.8,0.05,-0.04"), "ill-conditioned");
  expect_2(selftune("design --model -1.8,0.8,0.04,0.04 --zeta -1"), "zeta");
  expect_2(selftune("design --model -1.8,0.8,0.04,0.04 --wn 1000"), "wn");
  expect_2(selftune("design --model -1.8,0.8,0.04,0.04 --Ts nan"), "Ts");
  const Result help = selftune("--help");
  CHECK(help.status == 0);
  CHECK(help.out.find("run") != std::string::npos);
  std::filesystem::remove(bad);
}
