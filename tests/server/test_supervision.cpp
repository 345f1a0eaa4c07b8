// The supervisor against models it must not trust (issue 14's reproducers), through the
// headless runner, which takes the server's safety path.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include "server/experiment.hpp"
#include "server/runner.hpp"

using namespace selftune;

namespace {

struct Run {
  RunSummary summary;
  std::vector<Sample> samples;
};

Run run(const std::string& document) {
  Run out;
  out.summary = run_experiment(parse_experiment(nlohmann::json::parse(document)),
                               [&](const Sample& s) { out.samples.push_back(s); });
  return out;
}

}  // namespace

TEST_CASE("an order-2 fit whose controller is unstable on its own is refused: the PD keeps the loop, no chattering") {
  // La = 10 mH at 1 ms: the electrical pole is visible and the order-2 fit's design has alpha
  // about 1.07 (F's root outside the unit circle). Accepted, it chattered rail to rail on 99 % of
  // the samples with y 0.8 rad off.
  const Run r = run(R"({"sample_time":0.001,"duration":50,"mode":"pd","pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
    "plant":{"motor":{"La":0.01}},"events":[{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
    {"t":25,"prbs":{"enabled":false}},{"t":30,"mode":"adaptive"},{"t":32,"setpoint":2},{"t":40,"setpoint":0.5}]})");
  int saturated = 0, after = 0, unstable = 0, identified = 0;
  for (const Sample& s : r.samples) {
    if (s.t >= 5.0 && s.t < 25.0) {
      ++identified;
      unstable += s.design == DesignVerdict::unstable_controller;
    }
    if (s.t < 30.0) continue;
    ++after;
    saturated += s.saturated;
    CHECK(s.active == ActiveController::pd);  // never a controller worth running
  }
  MESSAGE("unstable_controller on " << unstable << " of " << identified << " identification samples; saturated on "
                                    << saturated << " of " << after << " samples after 30 s");
  CHECK(unstable > identified / 2);
  CHECK(saturated < after / 100);
  CHECK_FALSE(r.summary.fault);
  REQUIRE(r.summary.steps.size() == 3);
  CHECK(std::abs(r.samples.back().y - 0.5) < 0.01);  // the PD reaches the last setpoint
  // Order 3 fits this motor, and its design is accepted and runs.
  const Run order3 = run(R"({"sample_time":0.001,"duration":50,"mode":"pd","estimator":{"order":3},
    "pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
    "plant":{"motor":{"La":0.01}},"events":[{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
    {"t":25,"prbs":{"enabled":false}},{"t":30,"mode":"adaptive"},{"t":32,"setpoint":2},{"t":40,"setpoint":0.5}]})");
  CHECK(order3.samples.back().active == ActiveController::adaptive);
  REQUIRE(order3.summary.steps.size() == 3);
  CHECK(order3.summary.steps[2].settling_time.value_or(INFINITY) < 3.0);
}

TEST_CASE("a plant that runs away from settings of the other gain sign is a runaway fault at 0 V, not 2164 rad out") {
  // gain_sign -1 and a PD with negative gains for a motor that is not reversed: the PD is
  // positive feedback. Before, identification refused adaptive within 2 s, and the PD drove
  // the motor to 2164 rad at 10 V with no fault. The saturated output also drowns the PRBS, so
  // identification cannot confirm the sign (plant_sign); the runaway check does.
  const Run r = run(R"({"duration":30,"mode":"auto","pd":{"kp":-0.5,"kd":-2.5,"alpha":0.1},"supervisor":{"gain_sign":-1},
    "pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},"events":[{"t":5,"identification":true,"prbs":{"enabled":true}}]})");
  REQUIRE(r.summary.fault);
  CHECK(r.summary.fault->reason == "runaway");
  CHECK(r.summary.fault->detail.find("safety.runaway_after 0.25 s") != std::string::npos);
  MESSAGE("runaway at " << r.summary.fault->t << " s: " << r.summary.fault->detail);
  CHECK(r.summary.fault->t > 5.0);
  CHECK(r.summary.fault->t < 7.0);  // the PD saturates after about 1 s; 0.25 s after that
  double largest = 0.0;
  for (const Sample& s : r.samples) {
    largest = std::max(largest, std::abs(s.y));
    if (s.t >= r.summary.fault->t - 1e-9) CHECK(s.u == 0.0);
  }
  MESSAGE("largest |y| " << largest << " rad");
  CHECK(largest < 50.0);  // against 2164 rad; the motor turns at up to 90 rad/s at 10 V
  // The same with 10 mrad of sensor noise, at 1 ms, 50 ms and 0.1 s: a runaway every time.
  for (const char* sample_time : {"0.001", "0.05", "0.1"}) {
    for (int seed = 1; seed <= 3; ++seed) {
      CAPTURE(sample_time);
      CAPTURE(seed);
      const Run noisy = run(std::string(R"({"duration":15,"mode":"auto","sample_time":)") + sample_time +
                            R"(,"pd":{"kp":-0.5,"kd":-2.5,"alpha":0.1},"supervisor":{"gain_sign":-1},
        "plant":{"noise_std":0.01,"seed":)" + std::to_string(seed) + R"(},
        "pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},"events":[{"t":5,"identification":true,"prbs":{"enabled":true}}]})");
      REQUIRE(noisy.summary.fault);
      CHECK(noisy.summary.fault->reason == "runaway");
    }
  }
  // Soft limits the rig would have stop it earlier, as a soft_limit fault.
  const Run limited = run(R"({"duration":30,"mode":"auto","pd":{"kp":-0.5,"kd":-2.5,"alpha":0.1},"supervisor":{"gain_sign":-1},
    "safety":{"position_min":-2,"position_max":2},
    "pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},"events":[{"t":5,"identification":true,"prbs":{"enabled":true}}]})");
  REQUIRE(limited.summary.fault);
  CHECK(limited.summary.fault->reason == "soft_limit");
  // The settings that match the motor: no fault, and auto hands over.
  const Run matched = run(R"({"duration":30,"mode":"auto",
    "pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},"events":[{"t":5,"identification":true,"prbs":{"enabled":true}}]})");
  CHECK_FALSE(matched.summary.fault);
  CHECK(matched.summary.adaptive_at);
}

TEST_CASE("a motor braking from an overshoot under a saturated output is not a runaway, with or without noise") {
  // The first runaway rule (the error grew by 0.05 rad under a corrective saturated output)
  // faulted both: a stiff PD overshooting a 50 rad step by 8 rad, and a tenfold inertia braking
  // from 10 rad/s, slowly, under 10 mrad of sensor noise.
  const char* stiff = R"({"duration":10,"mode":"pd","pd":{"kp":50,"kd":2.5,"alpha":0.1},
    "events":[{"t":0,"setpoint":0},{"t":0.5,"setpoint":50}],"plant":{"noise_std":)";
  const char* heavy = R"({"duration":15,"mode":"pd","events":[{"t":0,"setpoint":50}],
    "plant":{"motor":{"Jm":0.19},"noise_std":)";
  for (const char* base : {stiff, heavy}) {
    for (int seed = 1; seed <= 10; ++seed) {
      CAPTURE(base);
      CAPTURE(seed);
      const std::string noise = seed == 1 ? "0" : "0.01";
      const Run r = run(std::string(base) + noise + R"(,"seed":)" + std::to_string(seed) + "}}");
      CHECK_FALSE(r.summary.fault);
      double peak = 0.0, saturated = 0.0;
      for (const Sample& s : r.samples) {
        peak = std::max(peak, s.y);
        saturated += s.saturated;
      }
      CHECK(peak > 55.0);       // it did overshoot, by 8 rad or more,
      CHECK(saturated > 50.0);  // braking under a saturated output
    }
  }
}
