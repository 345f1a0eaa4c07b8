// The supervisor against models it must not trust (issue 14's reproducers), through the
// headless runner, which takes the server's safety path.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <string>
#include <utility>
#include <vector>

#include "core/motor.hpp"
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
  // ... and the status says what would fit: order 3.
  CHECK(r.summary.suggested_order == 3);
  CHECK(r.samples.back().suggested_order == 3);
  // Order 3 fits this motor, and its design is accepted and runs.
  const Run order3 = run(R"({"sample_time":0.001,"duration":50,"mode":"pd","estimator":{"order":3},
    "pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
    "plant":{"motor":{"La":0.01}},"events":[{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
    {"t":25,"prbs":{"enabled":false}},{"t":30,"mode":"adaptive"},{"t":32,"setpoint":2},{"t":40,"setpoint":0.5}]})");
  CHECK(order3.samples.back().active == ActiveController::adaptive);
  REQUIRE(order3.summary.steps.size() == 3);
  CHECK(order3.summary.steps[2].settling_time.value_or(INFINITY) < 3.0);
  CHECK_FALSE(order3.summary.suggested_order);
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
  CHECK(largest < 100.0);  // against 2164 rad: 51 rad at the fault, 70 coasting; 90 rad/s at 10 V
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

namespace {

/// Issue 14's fourth reproducer: experiments/long-run.json cut to 150 s with a step at 120 s.
std::string long_run_cut(int seed, double noise, const std::string& estimator_extra = "") {
  return R"({"sample_time":0.001,"duration":150,"mode":"auto","plant":{"noise_std":)" + std::to_string(noise) +
         R"(,"seed":)" + std::to_string(seed) + R"(},"estimator":{"lambda":0.999)" + estimator_extra +
         R"(},"pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},"events":[{"t":0,"setpoint":1},
         {"t":1,"identification":true,"prbs":{"enabled":true,"amplitude":0.5,"divider":5}},
         {"t":30,"prbs":{"enabled":false}},{"t":120,"setpoint":2}]})";
}

/// The largest change of any estimate from its value when the PRBS stopped, relative to it,
/// over [30 s, until).
double drift(const Run& r, double until) {
  const Sample* at_stop = nullptr;
  double worst = 0.0;
  for (const Sample& s : r.samples) {
    if (s.t < 30.0 - 1e-9 || s.t > until) continue;
    if (!at_stop) at_stop = &s;
    for (int k = 0; k < 2 * s.order; ++k) {
      worst = std::max(worst, std::abs(s.theta[k] - at_stop->theta[k]) / std::abs(at_stop->theta[k]));
    }
  }
  return worst;
}

}  // namespace

TEST_CASE("at 1 kHz the controller's amplified sensor noise is not excitation: the estimates hold after the PRBS") {
  // Before, the adaptive law turned 10 urad of noise into 0.66 V rms of input increments, above
  // the threshold (a third of the 0.5 V PRBS): 2375 updates in the 2.4 s after the PRBS
  // stopped moved a2 by 68 %. The noise floor is measured once the PRBS is off.
  for (int seed = 1; seed <= 4; ++seed) {
    for (double noise : {1e-5, 5e-5}) {
      CAPTURE(seed);
      CAPTURE(noise);
      const Run r = run(long_run_cut(seed, noise));
      // At 50 urad the order-2 ERLS fit is biased (relative error 3.2 for seed 2) and its designs
      // are refused (unstable_controller, not_robust): the PD may keep the loop. The issue's
      // 10 urad hands over.
      if (noise == 1e-5) {
        REQUIRE(r.summary.adaptive_at);
        CHECK(*r.summary.adaptive_at < 30.0);
      }
      const double held = drift(r, 120.0);
      MESSAGE("seed " << seed << ", noise " << noise << ": estimates moved " << 100.0 * held << " % over 90 s");
      CHECK(held < 0.05);
      REQUIRE(r.summary.steps.size() == 2);
      CHECK(r.summary.steps[1].settling_time.value_or(INFINITY) < 2.0);  // the step at 120 s, as designed (1.1 s)
      // ... or the PD's 16 % where the designs are refused.
      CHECK(r.summary.steps[1].overshoot_pct < (r.samples.back().active == ActiveController::adaptive ? 2.0 : 17.0));
      // The floor is what the input increments are with the PRBS off: their rms over 60-90 s.
      double sum = 0.0, floor_at_90 = 0.0;
      int count = 0;
      for (std::size_t n = 2; n < r.samples.size(); ++n) {
        const Sample& s = r.samples[n];
        if (s.t < 60.0 || s.t >= 90.0) continue;
        const double du = r.samples[n - 1].u - r.samples[n - 2].u;
        sum += du * du;
        ++count;
        floor_at_90 = s.excitation_floor;
      }
      const double rms = std::sqrt(sum / count);
      CHECK(floor_at_90 <= 1.05 * rms);  // the least of eight 0.5 s blocks: at most the mean
      CHECK(floor_at_90 >= 0.8 * rms);
    }
  }
  // Without it (excitation_over_noise 0), the first reproducer's drift comes back.
  const Run without = run(long_run_cut(3, 1e-5, R"(,"excitation_over_noise":0)"));
  CHECK(drift(without, 120.0) > 0.5);
}

TEST_CASE("slow plants under noise: a braking overshoot is not a runaway, a slow runaway is one (adversarial session)") {
  // Healthy loops the segment rule faulted: a tenfold or hundredfold inertia, 1-2 V, braking.
  for (const char* healthy :
       {R"({"duration":30,"sample_time":0.1,"mode":"pd","voltage_limit":1,"pd":{"kp":5,"kd":2.5},
           "plant":{"motor":{"Jm":0.019},"noise_std":0.02,"seed":SEED},"events":[{"t":0,"setpoint":10}]})",
        R"({"duration":40,"sample_time":0.1,"mode":"pd","voltage_limit":1,
           "plant":{"motor":{"Jm":0.19},"noise_std":0.01,"seed":SEED},"events":[{"t":0,"setpoint":20}]})",
        R"({"duration":60,"sample_time":0.01,"mode":"pd","voltage_limit":2,
           "plant":{"motor":{"Jm":0.19},"noise_std":0.005,"seed":SEED},
           "events":[{"t":0,"setpoint":20},{"t":30,"setpoint":-20}]})"}) {
    for (int seed = 1; seed <= 5; ++seed) {
      const std::string form = healthy;
      const auto at = form.find("SEED");
      const std::string document = form.substr(0, at) + std::to_string(seed) + form.substr(at + 4);
      CAPTURE(document);
      CHECK_FALSE(run(document).summary.fault);
    }
  }
  // Runaways the segment rule missed: a wrong-sign PD on a hundredfold inertia at 1 V, and a
  // load beyond the torque of 1 V on it.
  for (const char* runaway :
       {R"({"duration":60,"sample_time":0.1,"mode":"pd","voltage_limit":1,"supervisor":{"gain_sign":-1},
           "pd":{"kp":-0.5,"kd":-2.5},"plant":{"motor":{"Jm":0.19},"noise_std":0.02,"seed":SEED},
           "events":[{"t":0,"setpoint":1}]})",
        R"({"duration":60,"sample_time":0.01,"mode":"pd","voltage_limit":1,
           "plant":{"motor":{"Jm":0.19},"noise_std":0.01,"seed":SEED},
           "events":[{"t":0,"setpoint":1},{"t":5,"plant":{"load_torque":0.1111}}]})"}) {
    for (int seed = 1; seed <= 5; ++seed) {
      const std::string form = runaway;
      const auto at = form.find("SEED");
      const std::string document = form.substr(0, at) + std::to_string(seed) + form.substr(at + 4);
      CAPTURE(document);
      const Run r = run(document);
      REQUIRE(r.summary.fault);
      CHECK(r.summary.fault->reason == "runaway");
      CHECK(r.summary.fault->t < 20.0);
    }
  }
}

namespace {

/// Issue 14's second reproducer, in `mode`: identify, stop, the plant changes by `change` (a
/// plant event's body) at 30 s, steps at 35 s and later. `extra` goes into the document's top level.
std::string stale_plant(const std::string& mode, const std::string& change, const std::string& extra = "") {
  const bool automatic = mode == "auto";
  return R"({"duration":70,"mode":")" + std::string(automatic ? "auto" : "pd") +
         R"(","pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},)" + extra +
         R"("events":[{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
          {"t":25,"identification":false,"prbs":{"enabled":false}},)" +
         (automatic ? std::string() : std::string(R"({"t":26,"mode":"adaptive"},)")) +
         R"({"t":30,"plant":)" + change + R"(},{"t":35,"setpoint":2},{"t":50,"setpoint":0.5},
          {"t":60,"setpoint":1.5}]})";
}

/// The same with the inertia becoming `jm`.
std::string stale_model(const std::string& mode, double jm, const std::string& extra = "") {
  return stale_plant(mode, R"({"Jm":)" + std::to_string(jm) + "}", extra);
}

/// Sign changes of r - y beyond +-band over [from, to): a sustained oscillation has many.
int crossings(const Run& r, double from, double to, double band = 0.05) {
  int count = 0, side = 0;
  for (const Sample& s : r.samples) {
    if (s.t < from || s.t >= to) continue;
    const double e = s.r - s.y;
    const int now = e > band ? 1 : (e < -band ? -1 : 0);
    if (now != 0 && now == -side) ++count;
    if (now != 0) side = now;
  }
  return count;
}

}  // namespace

TEST_CASE("a stale model is noticed: adaptive falls back to the PD, auto identifies again and hands back") {
  // Before: Jm x10 after identification gave steps of 163 % and 278 % that never settled (a
  // closed-loop pole at |z| = 1.0065), bounded only by saturation.
  const Run adaptive = run(stale_model("adaptive", 0.019));
  double fell_back_at = INFINITY;
  for (const Sample& s : adaptive.samples) {
    if (s.fallback != MonitorVerdict::ok && s.t < fell_back_at) fell_back_at = s.t;
  }
  MESSAGE("adaptive: fell back at " << fell_back_at << " s");
  CHECK(fell_back_at > 35.0);
  CHECK(fell_back_at < 37.0);  // the first overshoot, 1.3 s after the step
  CHECK(adaptive.samples.back().fallback == MonitorVerdict::overshoot);
  CHECK(adaptive.samples.back().active == ActiveController::pd);  // identification is off: the PD stays
  CHECK_FALSE(adaptive.samples.back().reidentifying);
  CHECK(crossings(adaptive, 40.0, 50.0) <= 3);  // the PD on the heavier motor: 36 % and settling
  CHECK(std::abs(adaptive.samples.back().y - 1.5) < 0.05);
  CHECK_FALSE(adaptive.summary.fault);

  // Auto: the same, then identification with the PRBS on by itself, and the adaptive loop back
  // with the new model, whose steps are as designed (1.1 s).
  for (double jm : {0.019, 0.0095}) {  // x10, x5
    CAPTURE(jm);
    const Run automatic = run(stale_model("auto", jm));
    double back_at = INFINITY, fell = INFINITY;
    bool prbs_by_itself = false;
    for (const Sample& s : automatic.samples) {
      if (s.t > 35.0 && s.fallback != MonitorVerdict::ok && s.t < fell) fell = s.t;
      prbs_by_itself = prbs_by_itself || (s.reidentifying && s.prbs != 0.0 && s.ident == IdentState::updating);
      if (s.t > fell && s.fallback == MonitorVerdict::ok && s.active == ActiveController::adaptive && s.t < back_at) {
        back_at = s.t;
      }
    }
    MESSAGE("Jm " << jm << ": fell back at " << fell << " s, adaptive again at " << back_at << " s");
    CHECK(fell < 40.0);
    CHECK(prbs_by_itself);
    CHECK(back_at < 50.0);
    REQUIRE(automatic.summary.steps.size() == 4);
    for (std::size_t i = 2; i < 4; ++i) {
      CAPTURE(i);
      CHECK(automatic.summary.steps[i].overshoot_pct < 5.0);
      CHECK(automatic.summary.steps[i].settling_time.value_or(INFINITY) < 2.0);
    }
    CHECK(crossings(automatic, 50.0, 70.0) <= 2);
    CHECK_FALSE(automatic.summary.fault);
  }

  // reidentify false: auto stays on the PD.
  const Run manual = run(stale_model("auto", 0.019, R"("supervisor":{"reidentify":false},)"));
  CHECK(manual.samples.back().fallback == MonitorVerdict::overshoot);
  CHECK(manual.samples.back().active == ActiveController::pd);
  // oscillation_band 0 turns the monitor off: the old behaviour, a step that does not settle.
  const Run off = run(stale_model("adaptive", 0.019, R"("supervisor":{"oscillation_band":0},)"));
  CHECK(off.samples.back().fallback == MonitorVerdict::ok);
  CHECK(crossings(off, 36.0, 50.0) >= 6);
}

TEST_CASE("the monitor leaves healthy loops alone: shipped adaptive scenarios and noisy seeds never fall back") {
  for (int seed = 1; seed <= 5; ++seed) {
    CAPTURE(seed);
    const Run noisy = run(R"({"duration":50,"mode":"auto","plant":{"noise_std":0.002,"seed":)" + std::to_string(seed) +
                          R"(},"pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},"events":[{"t":0,"setpoint":1},
       {"t":5,"identification":true,"prbs":{"enabled":true}},{"t":25,"prbs":{"enabled":false}},
       {"t":30,"setpoint":2},{"t":35,"setpoint":0.5},{"t":40,"setpoint":0.55},{"t":45,"plant":{"load_torque":0.02}}]})");
    for (const Sample& s : noisy.samples) {
      CAPTURE(s.t);
      REQUIRE(s.fallback == MonitorVerdict::ok);
    }
    CHECK_FALSE(noisy.summary.suggested_order);  // order 2 fits this motor
  }
}

TEST_CASE("a stale model that leaves the output chattering between its limits is noticed (lighter motor, stronger torque)") {
  // Jm x0.3 or x0.2, Km x3 after identification: the stale design switched the output rail to
  // rail every few samples with the motor stuck 0.3-1.3 rad from the setpoint, its error never
  // crossing it, so neither the overshoot nor the ringing check saw it.
  struct Case {
    const char* sample_time;
    const char* change;
    double fall_by = 33.5;            ///< s: the change is at 30 s
    double back_by = 35.0;            ///< s, in auto
    std::size_t first_designed = 1;   ///< the first step as designed again (steps at 0, 35, 50, 60 s)
  };
  // Ra x0.3 at 50 ms (an adversarial session) swings the output +-10 V at a period of about 3
  // samples, at a rail on a third of them only: the swings are chatter too. That loop stays at
  // rest until the step at 35 s.
  for (const Case c : {Case{"0.002", R"({"Jm":0.00057})"}, Case{"0.002", R"({"Km":0.3})"}, Case{"0.01", R"({"Jm":0.00038})"},
                       Case{"0.05", R"({"Ra":0.405})", 39.5, 45.0, 2}}) {
    const std::string sample_time = c.sample_time, change = c.change;
    CAPTURE(sample_time);
    CAPTURE(change);
    const std::string ts = std::string(R"("sample_time":)") + c.sample_time + ",";
    const Run adaptive = run(stale_plant("adaptive", c.change, ts));
    double fell = INFINITY;
    for (const Sample& s : adaptive.samples) {
      if (s.fallback != MonitorVerdict::ok && s.t < fell) fell = s.t;
    }
    MESSAGE("adaptive: fell back at " << fell << " s");
    CHECK(fell < c.fall_by);
    CHECK(adaptive.samples.back().fallback == MonitorVerdict::chatter);
    REQUIRE(adaptive.summary.fallbacks.size() == 1);  // the summary says so
    CHECK(adaptive.summary.fallbacks[0].t == fell);
    CHECK(adaptive.summary.fallbacks[0].reason == "chatter");
    CHECK_FALSE(adaptive.summary.fallbacks[0].until.has_value());
    CHECK_FALSE(adaptive.summary.fallbacks[0].reidentified);
    CHECK(std::abs(adaptive.samples.back().y - 1.5) < 0.05);  // the PD holds the last setpoint
    CHECK_FALSE(adaptive.summary.fault);

    const Run automatic = run(stale_plant("auto", c.change, ts));
    double auto_fell = INFINITY, back_at = INFINITY;
    for (const Sample& s : automatic.samples) {
      if (s.fallback == MonitorVerdict::chatter && s.t < auto_fell) auto_fell = s.t;
      if (s.t > auto_fell && s.fallback == MonitorVerdict::ok && s.active == ActiveController::adaptive && s.t < back_at) {
        back_at = s.t;
      }
    }
    MESSAGE("auto: fell back at " << auto_fell << " s, adaptive again at " << back_at << " s");
    CHECK(auto_fell < c.fall_by);
    CHECK(back_at < c.back_by);
    const nlohmann::json fallbacks = to_json(automatic.summary)["fallbacks"];
    REQUIRE(fallbacks.size() == 1);
    CHECK(fallbacks[0]["t"] == auto_fell);
    CHECK(fallbacks[0]["reason"] == "chatter");
    CHECK(fallbacks[0]["until"] == back_at);
    CHECK(fallbacks[0]["reidentified"] == true);
    REQUIRE(automatic.summary.steps.size() == 4);
    for (std::size_t i = c.first_designed; i < 4; ++i) {  // steps as designed with the new model: 0.15 %, 1.18 s
      CAPTURE(i);
      CHECK(automatic.summary.steps[i].overshoot_pct < 1.0);
      CHECK(automatic.summary.steps[i].settling_time.value_or(INFINITY) < 1.5);
    }
    CHECK_FALSE(automatic.summary.fault);
  }
}

TEST_CASE("the monitor leaves disturbances and interrupted steps alone (adversarial session)") {
  // A load while a step is still settling (0.5 s in, at rest by 1 s) and a setpoint changed
  // 0.3 s into a step: the motor's motion carries it past the new setpoint. Both fell back to
  // the PD with an exact model, the load leaving 0.5 rad of steady error. The model is identified
  // before the noise comes on: through 1 mrad at 500 Hz and 1 kHz the order-2 ERLS fit is off
  // by 3 to 38 times its size, and its designs are refused as not_robust. There the noise is
  // 0.1 mrad and 10 urad: the exact model's design with the observer at the origin turns
  // 1 mrad at 500 Hz, and 0.1 mrad at 1 kHz, into chatter, which the monitor rightly reports.
  for (const auto& [sample_time, noise] : {std::pair{"0.01", "0.001"}, {"0.002", "0.0001"}, {"0.001", "0.00001"}}) {
    CAPTURE(sample_time);
    for (const std::string events : {R"({"t":35,"setpoint":2},{"t":36.5,"plant":{"load_torque":0.1}},{"t":38,"setpoint":1})",
                               R"({"t":35,"setpoint":2},{"t":35.3,"setpoint":1.5},{"t":36,"setpoint":1},{"t":36.2,"setpoint":3})"}) {
      CAPTURE(events);
      const Run r = run(std::string(R"({"duration":42,"sample_time":)") + sample_time +
                        R"(,"mode":"pd","pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
        "events":[{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
        {"t":25,"identification":false,"prbs":{"enabled":false},"plant":{"noise_std":)" +
                        noise + R"(}},{"t":26,"mode":"adaptive"},)" + events + "]}");
      for (const Sample& s : r.samples) {
        CAPTURE(s.t);
        REQUIRE(s.fallback == MonitorVerdict::ok);
      }
      CHECK(r.samples.back().active == ActiveController::adaptive);
    }
  }
}

TEST_CASE("a load beyond the motor's torque under sensor noise is a runaway, though noise dips the output off the limit") {
  // Found by an adversarial session: at 2 mrad the controller's output fell off the 5 V limit
  // every few samples (its longest saturated run 17 samples), every run was too short to judge,
  // and the motor ran 362 rad away with no fault. The exact model, adaptive, 0.5 N m at 10 s.
  // (At 10 mrad 4 of 5 seeds fault, some only at top speed, 80-120 rad out: docs/algorithms.md 8.)
  for (int seed = 1; seed <= 5; ++seed) {
    CAPTURE(seed);
    const Run r = run(R"({"sample_time":0.005,"duration":14,"mode":"pd","voltage_limit":5,
      "plant":{"noise_std":0.002,"seed":)" + std::to_string(seed) + R"(,"voltage_limit":5},
      "estimator":{"order":2,"theta0":[-1.978625410548183,0.9786312221423638,0.00041097864540882436,0.0005481767406402121]},
      "pole_placement":{"zeta":1.0,"wn":2,"form":"2dof","observer_pole":0.7},
      "events":[{"t":0,"setpoint":1.0},{"t":5.0,"mode":"adaptive"},{"t":10.0,"plant":{"load_torque":0.5}}]})");
    REQUIRE(r.summary.fault);
    CHECK(r.summary.fault->reason == "runaway");
    CHECK(r.summary.fault->t > 10.0);
    CHECK(r.summary.fault->t < 11.0);  // 10.29-10.8 s
  }
}

TEST_CASE("healthy loops the monitor used to fall back on (adversarial session)") {
  // The sensor's noise rising from 2 to 8 mrad under the adaptive loop: "oscillation" on 20 of
  // 20 seeds when the noise estimate was kept fixed. Exact model, 50 ms.
  for (int seed = 1; seed <= 5; ++seed) {
    CAPTURE(seed);
    const Run r = run(R"({"sample_time":0.05,"duration":40,"mode":"adaptive","plant":{"noise_std":0.002,"seed":)" +
                      std::to_string(seed) + R"(},
      "estimator":{"theta0":[-1.80563537652512,0.80563537652512,0.04475349765659821,0.04303630589213116]},"pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
      "events":[{"t":0,"setpoint":1},{"t":10,"plant":{"noise_std":0.008}},{"t":20,"setpoint":2},{"t":30,"setpoint":1}]})");
    CHECK(r.summary.fallbacks.empty());
    CHECK(r.samples.back().active == ActiveController::adaptive);
  }
  // The paper form with setpoints changed every 0.1-0.5 s: each change kicks the output rail to
  // rail for a few samples (the paper form's derivative on the error's jump), which is no
  // stale model. It fell back for "chatter".
  for (const std::string period : {"0.1", "0.2", "0.3"}) {
    CAPTURE(period);
    std::string events = R"([{"t":0,"setpoint":0}, {"t":4,"mode":"adaptive"})";
    const double dt = std::stod(period);
    for (int k = 0; k < 20; ++k) {
      events += R"(,{"t":)" + std::to_string(10.0 + dt * k) + R"(,"setpoint":)" + std::to_string(k % 2 == 0 ? 2.0 : -1.0) + "}";
    }
    const Run r = run(R"({"duration":20,"mode":"pd","voltage_limit":3,"plant":{"voltage_limit":3},
      "estimator":{"theta0":[-1.80563537652512,0.80563537652512,0.04475349765659821,0.04303630589213116]},"pole_placement":{"zeta":0.9,"wn":4,"form":"paper"},
      "events":)" + events + "]}");
    CHECK(r.summary.fallbacks.empty());
  }
}

TEST_CASE("auto's own re-identification gives up after supervisor.reidentify_timeout: the PRBS stops, the PD stays") {
  // Jm x10 and 20 mrad of noise: identification does not converge again, and the PRBS would
  // shake the rig for ever.
  const Run r = run(stale_plant("auto", R"({"Jm":0.019,"noise_std":0.02})", R"("supervisor":{"reidentify_timeout":10},)"));
  REQUIRE(r.summary.fallbacks.size() == 1);
  const double fell = r.summary.fallbacks[0].t;
  CHECK(r.summary.fallbacks[0].reidentified);
  CHECK_FALSE(r.summary.fallbacks[0].until);
  int prbs_late = 0, prbs_during = 0;
  for (const Sample& s : r.samples) {
    if (s.t > fell + 0.1 && s.t < fell + 9.9) prbs_during += s.prbs != 0.0;
    if (s.t > fell + 10.1) {
      prbs_late += s.prbs != 0.0;
      REQUIRE(s.active == ActiveController::pd);
      REQUIRE_FALSE(s.reidentifying);
    }
  }
  CHECK(prbs_during > 100);
  CHECK(prbs_late == 0);
}

TEST_CASE("an amplifier that saturates below the loop's voltage limit biases nothing: the simulator reports what it applied") {
  // Issue 14 item 5: plant.voltage_limit 1 V under the loop's 10 V biased the estimates by 77-85 %.
  const Run r = run(R"({"duration":12,"mode":"pd","plant":{"voltage_limit":1},
    "events":[{"t":0,"setpoint":3},{"t":2,"identification":true,"prbs":{"enabled":true}},{"t":6,"setpoint":-3},
    {"t":11,"identification":false}]})");
  int beyond = 0;
  for (const Sample& s : r.samples) beyond += std::abs(s.u) > 1.0;
  MESSAGE(beyond << " samples commanded beyond the amplifier's 1 V; final relative error "
                 << r.summary.identification.at(0).final_relative_error);
  CHECK(beyond > 8);
  CHECK(r.summary.final_relative_error_below(1e-3));
  CHECK(r.summary.ident_samples[static_cast<std::size_t>(IdentState::saturated)] == 0);
}

TEST_CASE("a reversed loop is a runaway while its setpoint moves, and at slow sampling within seconds (adversarial session)") {
  // Setpoint changed by 10 mrad every 0.5 s: every change started the runaway check again and
  // the motor reached -1754 rad with no fault. At 0.1 s the check waited for 50 readings: 5.2 s.
  std::string ramp = R"({"duration":20,"supervisor":{"gain_sign":-1},"pd":{"kp":-0.5,"kd":-2.5},"events":[)";
  for (int k = 0; k < 40; ++k) {  // appended piece by piece: GCC 12 warns falsely on a + chain (PR 105329)
    if (k > 0) ramp += ',';
    ramp += R"({"t":)";
    ramp += std::to_string(0.5 * k);
    ramp += R"(,"setpoint":)";
    ramp += std::to_string(1.0 + 0.01 * k);
    ramp += '}';
  }
  ramp += "]}";
  const Run moving = run(ramp);
  REQUIRE(moving.summary.fault);
  CHECK(moving.summary.fault->reason == "runaway");
  CHECK(moving.summary.fault->t < 1.5);
  const Run slow = run(R"({"duration":30,"sample_time":0.1,"supervisor":{"gain_sign":-1},"pd":{"kp":-0.5,"kd":-2.5},
    "events":[{"t":0,"setpoint":1}]})");
  REQUIRE(slow.summary.fault);
  CHECK(slow.summary.fault->reason == "runaway");
  CHECK(slow.summary.fault->t < 2.0);
  MESSAGE("runaway fault at " << moving.summary.fault->t << " s with the setpoint moving, at " << slow.summary.fault->t
                              << " s at Ts 0.1 s");
}

TEST_CASE("the PRBS switched on under a load held near the limit: withheld there, the load stays held (adversarial session)") {
  // 0.21 N m at a 3 V limit needs 2.835 V. The PRBS (0.3 V) kept clear of the limit left the
  // control 2.7 V, clipped it took 3 V and 2.54 V in turn: both lost the load, a runaway fault
  // at -0.46 rad, then 318-347 rad at 0 V.
  const Run r = run(R"({"duration":50,"voltage_limit":3,"mode":"auto","pole_placement":{"zeta":0.9,"wn":4.0,"form":"2dof"},
    "events":[{"t":0,"setpoint":1},{"t":2,"identification":true,"prbs":{"enabled":true}},
    {"t":22,"prbs":{"enabled":false},"identification":false},{"t":23,"mode":"adaptive"},
    {"t":25,"plant":{"load_torque":0.21}},{"t":35,"identification":true,"prbs":{"enabled":true}}]})");
  double lowest = INFINITY;
  for (const Sample& s : r.samples) {
    if (s.t >= 35.0) lowest = std::min(lowest, s.y);
  }
  MESSAGE("lowest y after the PRBS came on: " << lowest << " rad; PRBS withheld on " << r.summary.prbs_withheld_samples
                                              << " samples");
  CHECK_FALSE(r.summary.fault);
  CHECK(lowest > 0.5);
  CHECK(r.summary.prbs_withheld_samples > 0);
}

TEST_CASE("convergence by uncertainty: with lambda 0.9 and 2 mrad of noise auto hands over, and the steps are as designed") {
  // The issue's item 5: the noisy estimate moves by more than 5 % a window, so the movement test
  // never passed and auto stayed on the PD. Its designs are robust to 6 deviations: converged.
  for (int seed = 1; seed <= 5; ++seed) {
    CAPTURE(seed);
    const std::string document = R"({"duration":55,"mode":"auto","estimator":{"lambda":0.9},"plant":{"noise_std":0.002,"seed":)" +
                                 std::to_string(seed) + R"(},"pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
      "events":[{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
      {"t":30,"identification":false,"prbs":{"enabled":false}},{"t":35,"setpoint":2},{"t":45,"setpoint":0.5}]})";
    const Run r = run(document);
    REQUIRE(r.summary.adaptive_at);
    CHECK(*r.summary.adaptive_at < 15.0);
    CHECK(r.summary.fallbacks.empty());
    REQUIRE(r.summary.steps.size() == 3);
    for (std::size_t i = 1; i < 3; ++i) {  // designed: 0.15 %, 1.18 s
      CAPTURE(i);
      CHECK(r.summary.steps[i].overshoot_pct < 2.0);
      CHECK(r.summary.steps[i].settling_time.value_or(INFINITY) < 1.5);
    }
    MESSAGE("seed " << seed << ": adaptive at " << *r.summary.adaptive_at << " s, steps " << r.summary.steps[1].overshoot_pct
                    << " % / " << *r.summary.steps[1].settling_time << " s");
    // Movement alone (the check off) never converges.
    nlohmann::json old = nlohmann::json::parse(document);
    old["supervisor"] = {{"robust_sigmas", 0}};
    CHECK_FALSE(run(old.dump()).summary.adaptive_at);
  }
}

TEST_CASE("after a fall-back a model is handed back only when precise, and the second fall-back is final (adversarial session)") {
  // F12: La to 0.2 H under an order-2 model. The re-identified model "converged" by the
  // movement test and was handed back at 52.85 s: steps of 56 % and 81 %, then a second
  // fall-back. Its designs are robust to 3 deviations but not to 6: the PD keeps the loop.
  const Run bad = run(R"({"duration":60,"mode":"auto","pole_placement":{"zeta":0.9,"wn":4.0,"form":"2dof"},
    "events":[{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
    {"t":25,"prbs":{"enabled":false},"identification":false},{"t":28,"plant":{"La":0.2}},{"t":30,"setpoint":2},
    {"t":36,"setpoint":0.5},{"t":42,"setpoint":1.5},{"t":48,"setpoint":0},{"t":54,"setpoint":1}]})");
  REQUIRE(bad.summary.fallbacks.size() == 1);
  const double fell = bad.summary.fallbacks[0].t;
  CHECK(fell < 32.0);
  for (const Sample& s : bad.samples) {
    if (s.t > fell + 0.1) REQUIRE(s.active == ActiveController::pd);
  }
  CHECK_FALSE(bad.summary.fault);
  // F11: lab-servo with observer poles at 0.3 and 0.5 fell back, was handed back to a design
  // that oscillated again, and again: at most two fall-backs now, the second final.
  int final_fallbacks = 0;
  for (const std::string observer : {"0.3", "0.5"}) {
    for (int seed = 1; seed <= 5; ++seed) {
      CAPTURE(observer);
      CAPTURE(seed);
      const Run r = run(R"({"duration":160,"mode":"auto","plant":{"preset":"lab-servo","seed":)" + std::to_string(seed) +
                        R"(},"estimator":{"lambda":0.99,"friction_model":true},"pole_placement":{"zeta":0.9,"wn":4.0,
        "form":"2dof","hold_band":0.01,"friction_compensation":true,"observer_pole":)" + observer + R"(},
        "events":[{"t":0,"setpoint":0.5,"identification":true,"prbs":{"enabled":true,"amplitude":"auto"}},
        {"t":25,"prbs":{"enabled":false}},{"t":30,"setpoint":1.5},{"t":40,"setpoint":0.5}]})");
      const auto& fallbacks = r.summary.fallbacks;
      CHECK(fallbacks.size() <= 2);
      if (fallbacks.size() == 2) {
        ++final_fallbacks;
        CHECK_FALSE(fallbacks[1].reidentified);
        CHECK_FALSE(fallbacks[1].until);
        CHECK(r.samples.back().fallback_final);
        for (const Sample& s : r.samples) {
          if (s.t > fallbacks[1].t + 0.1) REQUIRE(s.active == ActiveController::pd);
        }
      }
      CHECK_FALSE(r.summary.fault);
    }
  }
  MESSAGE("lab-servo, observer 0.3 and 0.5, seeds 1-5: " << final_fallbacks << " of 10 ended on a final fall-back");
}

TEST_CASE("a running adaptive loop in auto keeps its last good controller through refused designs, unless they persist as it struggles (adversarial sessions)") {
  // A 0.1 N m load while adaptive with identification on kicks the estimate (it has no offset
  // term): its designs are refused for a while. Auto used to leave for the PD, which without
  // integral action held the motor 2.7 rad off: for good at first, then (identifying again)
  // until re-identification converged, or for the remaining 124 s where it never did.
  for (const char* load :
       {R"({"duration":75,"mode":"auto","pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
          "events":[{"t":0,"setpoint":1},{"t":2,"identification":true,"prbs":{"enabled":true}},{"t":20,"prbs":{"enabled":false}},
          {"t":30,"plant":{"load_torque":0.1}},{"t":45,"setpoint":2},{"t":60,"setpoint":1}]})",
        R"({"duration":75,"mode":"auto","pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
          "events":[{"t":0,"setpoint":1},{"t":1,"identification":true,"prbs":{"enabled":true}},{"t":20,"prbs":{"enabled":false}},
          {"t":24,"plant":{"load_torque":0.1}},{"t":25,"setpoint":2},{"t":45,"setpoint":1}]})"}) {
    CAPTURE(load);
    const Run r = run(load);
    int refused = 0;
    for (const Sample& s : r.samples) refused += s.t > 24.0 && s.design != DesignVerdict::ok;
    MESSAGE(refused << " refused designs after the load");
    CHECK(refused > 0);
    CHECK(r.summary.fallbacks.empty());
    for (const Sample& s : r.samples) {
      if (s.t > 10.0) REQUIRE(s.active == ActiveController::adaptive);
    }
    REQUIRE(r.summary.steps.size() == 3);
    for (std::size_t i = 1; i < 3; ++i) {
      CAPTURE(i);
      CHECK(std::abs(r.summary.steps[i].steady_state_error) < 0.01);
      CHECK(r.summary.steps[i].settling_time.value_or(INFINITY) < 3.0);
    }
  }
  // ... but not through a plant that changed: La 0.56 mH -> 0.2 H under the PRBS refused 588 of
  // the next 601 designs, and the old controller, kept, cycled rail to rail +-1.5 rad for 30 s
  // (an adversarial session). Refused for a window while the output saturates: invalid_model,
  // the PD, identifying on.
  const Run changed = run(R"({"duration":60,"pole_placement":{"zeta":0.9,"wn":4.0,"form":"2dof"},"mode":"auto",
    "events":[{"t":0,"setpoint":1.0},{"t":5,"identification":true,"prbs":{"enabled":true}},{"t":30,"plant":{"La":0.2}}]})");
  REQUIRE_FALSE(changed.summary.fallbacks.empty());
  CHECK(changed.summary.fallbacks[0].reason == "invalid_model");
  CHECK(changed.summary.fallbacks[0].t < 34.0);
  int at_limit = 0;
  for (const Sample& s : changed.samples) at_limit += s.t > 30.0 && s.saturated;
  MESSAGE("La -> 0.2 H: invalid_model at " << changed.summary.fallbacks[0].t << " s, " << at_limit << " samples at the limit");
  CHECK(at_limit < 20);
  double worst = 0.0;  // the PD under the PRBS, which identification keeps on: 0.26 rad at most
  for (const Sample& s : changed.samples) worst = std::max(worst, s.t > 35.0 ? std::abs(s.r - s.y) : 0.0);
  CHECK(worst < 0.4);
  // At 0.5 ms the order-2 fit's identification transient found the order wrong and cleared it
  // again five times in 12 s; auto left the loop, which ran as designed, for the PD each time.
  const Run fast = run(R"({"sample_time":0.0005,"duration":50,"mode":"auto","pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
    "events":[{"t":0,"setpoint":1},{"t":1,"identification":true,"prbs":{"enabled":true}},{"t":20,"prbs":{"enabled":false}},
    {"t":25,"setpoint":2},{"t":35,"setpoint":0.5},{"t":45,"setpoint":1.5}]})");
  CHECK(fast.summary.fallbacks.empty());
  REQUIRE(fast.summary.steps.size() == 4);
  for (std::size_t i = 1; i < 4; ++i) CHECK(fast.summary.steps[i].settling_time.value_or(INFINITY) < 1.5);
  // Two plant changes (Jm x10, then x100) with a step answered as designed between them: two
  // overshoot fall-backs, neither final (the second is a new fault, not the handed-back model
  // failing again), each identified again and handed back.
  const Run twice = run(R"({"duration":110,"mode":"auto","pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
    "events":[{"t":0,"setpoint":1},{"t":2,"identification":true,"prbs":{"enabled":true}},{"t":20,"prbs":{"enabled":false}},
    {"t":28,"plant":{"Jm":0.019}},{"t":30,"setpoint":2},{"t":45,"setpoint":1},{"t":50,"plant":{"Jm":0.19}},{"t":52,"setpoint":2},
    {"t":80,"setpoint":1},{"t":95,"setpoint":2}]})");
  REQUIRE(twice.summary.fallbacks.size() == 2);
  for (const FallbackEpisode& episode : twice.summary.fallbacks) {
    CHECK(episode.reason == "overshoot");
    CHECK(episode.reidentified);
    CHECK(episode.until);
  }
  CHECK_FALSE(twice.samples.back().fallback_final);
  REQUIRE(twice.summary.steps.size() == 6);
  for (std::size_t i = 4; i < 6; ++i) {  // after the second hand-back, as designed: 0.1 %, 1.35 s
    CAPTURE(i);
    CHECK(twice.summary.steps[i].overshoot_pct < 1.0);
    CHECK(twice.summary.steps[i].settling_time.value_or(INFINITY) < 2.0);
  }
}

TEST_CASE("robust_sigmas 0 is the movement test alone, hand-backs included (adversarial session)") {
  // With the check off, the precise-model rule for hand-backs could never pass: auto stayed on
  // the PD after a fall-back though the re-identified model was exact.
  const Run r = run(R"({"duration":80,"mode":"auto","supervisor":{"robust_sigmas":0},
    "pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},"events":[{"t":0,"setpoint":1},
    {"t":2,"identification":true,"prbs":{"enabled":true}},{"t":20,"prbs":{"enabled":false}},{"t":28,"plant":{"Jm":0.019}},
    {"t":30,"setpoint":2},{"t":60,"setpoint":1},{"t":70,"setpoint":2}]})");
  REQUIRE(r.summary.fallbacks.size() == 1);
  REQUIRE(r.summary.fallbacks[0].until);
  CHECK(*r.summary.fallbacks[0].until < 45.0);
  REQUIRE(r.summary.steps.size() == 4);
  CHECK(r.summary.steps[3].overshoot_pct < 1.0);
  for (const Sample& s : r.samples) REQUIRE(s.design != DesignVerdict::not_robust);
}

TEST_CASE("a design that chatters under the PRBS is noticed while the PRBS runs (adversarial session)") {
  // Mode adaptive, order 2, La = 50 mH at 10 ms: a design adopted at 6.26 s chattered rail to
  // rail on 289 of the next 599 samples, unjudged until the PRBS stopped at 12 s. The control
  // part of the output (without the PRBS) is checked for chatter meanwhile.
  const Run r = run(R"({"sample_time":0.01,"duration":30,"mode":"adaptive","estimator":{"order":2,"lambda":0.98},
    "prbs":{"amplitude":0.5},"pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
    "plant":{"motor":{"La":0.05},"noise_std":0.0001,"seed":1},"events":[{"t":0,"setpoint":1},
    {"t":1,"identification":true,"prbs":{"enabled":true}},{"t":12,"prbs":{"enabled":false}},{"t":15,"setpoint":2},
    {"t":22,"setpoint":0.5}]})");
  REQUIRE_FALSE(r.summary.fallbacks.empty());
  CHECK(r.summary.fallbacks[0].reason == "chatter");
  CHECK(r.summary.fallbacks[0].t < 8.0);
  int at_rail = 0;
  for (const Sample& s : r.samples) at_rail += std::abs(s.u) >= 10.0;
  MESSAGE("fell back at " << r.summary.fallbacks[0].t << " s; " << at_rail << " samples at the rail");
  CHECK(at_rail < 60);
  CHECK_FALSE(r.summary.fault);
  REQUIRE(r.summary.steps.size() == 3);
  CHECK(std::abs(r.samples.back().y - 0.5) < 0.01);
  // A PRBS as large as half the limit under a good design is no chatter.
  const Run good = run(R"({"duration":40,"mode":"auto","voltage_limit":2,"pole_placement":{"zeta":0.9,"wn":4,"form":"2dof"},
    "events":[{"t":0,"setpoint":1},{"t":2,"identification":true,"prbs":{"enabled":true,"amplitude":1}},
    {"t":35,"prbs":{"enabled":false}}]})");
  REQUIRE(good.summary.adaptive_at);
  CHECK(good.summary.fallbacks.empty());
}

namespace {

/// Seeded draws for the variant sweep (splitmix64: the same on every platform and library).
class Draws {
 public:
  explicit Draws(std::uint64_t seed) : state_(seed) {}
  double uniform(double lo, double hi) {
    state_ += 0x9e3779b97f4a7c15ULL;
    std::uint64_t z = state_;
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    z ^= z >> 31;
    return lo + (hi - lo) * static_cast<double>(z >> 11) * 0x1.0p-53;
  }
  /// Log-uniform in [lo, hi].
  double scale(double lo, double hi) { return std::exp(uniform(std::log(lo), std::log(hi))); }
  template <typename T>
  T pick(std::initializer_list<T> options) {
    const auto i = static_cast<std::size_t>(uniform(0.0, static_cast<double>(options.size())));
    return *(options.begin() + std::min(i, options.size() - 1));
  }

 private:
  std::uint64_t state_;
};

/// A motor within +-50 % (log-uniform) of the default on Ra, Jm, Bm and Km = Kb; La as given.
nlohmann::json varied_motor(Draws& draw, double la) {
  const MotorParams nominal;
  const double k = nominal.Km * draw.scale(0.5, 1.5);
  return {{"Ra", nominal.Ra * draw.scale(0.5, 1.5)}, {"Jm", nominal.Jm * draw.scale(0.5, 1.5)},
          {"Bm", nominal.Bm * draw.scale(0.5, 1.5)}, {"Km", k}, {"Kb", k}, {"La", la}};
}

struct EndState {
  double error = 0.0;       ///< |r - y| at the last sample, rad
  int saturated = 0;        ///< samples at the limit from `from` on
  int crossings = 0;        ///< sign changes of r - y beyond +-0.05 rad from `from` on
};

EndState end_state(const Run& r, double from) {
  EndState out;
  out.error = std::abs(r.samples.back().r - r.samples.back().y);
  out.crossings = crossings(r, from, INFINITY);
  for (const Sample& s : r.samples) out.saturated += s.t >= from && s.saturated;
  return out;
}

}  // namespace

TEST_CASE("seeded variants of issue 14's reproducers end stable and safe: other motors, rates and changes") {
  // 1: an order-2 fit of a motor with a slow electrical pole (La 1-20 mH) at 1-10 ms. Designs
  // that look stable and precise may still chatter: the monitor falls back within 1.5 s.
  int chattered = 0, worst_saturated = 0;
  double latest = 0.0;
  for (int seed = 1; seed <= 40; ++seed) {
    Draws draw(1000 + seed);
    const double ts = draw.pick({0.001, 0.002, 0.005, 0.01});
    const nlohmann::json doc = {
        {"sample_time", ts}, {"duration", 50}, {"mode", "pd"},
        {"pole_placement", {{"zeta", 0.9}, {"wn", 4}, {"form", draw.pick({"2dof", "paper"})}}},
        {"plant", {{"motor", varied_motor(draw, draw.scale(1e-3, 2e-2))}}},
        {"events", nlohmann::json::parse(R"([{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
          {"t":25,"prbs":{"enabled":false}},{"t":30,"mode":"adaptive"},{"t":32,"setpoint":2},{"t":40,"setpoint":0.5}])")}};
    CAPTURE(doc.dump());
    const Run r = run(doc.dump());
    CHECK_FALSE(r.summary.fault);
    const EndState end = end_state(r, 45.0);
    CHECK(end.error < 0.01);
    CHECK(end.saturated == 0);
    CHECK(end.crossings == 0);
    int saturated = 0, after = 0;
    for (const Sample& s : r.samples) {
      if (s.t < 30.0) continue;
      ++after;
      saturated += s.saturated;
    }
    CHECK(saturated < after / 10);
    worst_saturated = std::max(worst_saturated, 100 * saturated / after);
    if (!r.summary.fallbacks.empty()) {
      ++chattered;
      latest = std::max(latest, r.summary.fallbacks[0].t - 30.0);
      CHECK(r.summary.fallbacks[0].reason == "chatter");
    }
  }
  MESSAGE("1: " << chattered << " of 40 fell back, at most " << latest << " s after adaptive started; at most "
                << worst_saturated << " % of samples saturated after 30 s");

  // 2: a stale model: identification stopped, then the inertia x3-10 or x0.2-0.4, in adaptive
  // and auto, at 5-50 ms, with and without noise.
  int fell_back = 0;
  for (int seed = 1; seed <= 32; ++seed) {
    Draws draw(2000 + seed);
    const double ts = draw.pick({0.005, 0.01, 0.02, 0.05});
    const bool automatic = draw.uniform(0.0, 1.0) < 0.5;
    const double factor = draw.uniform(0.0, 1.0) < 0.5 ? draw.uniform(3.0, 10.0) : draw.uniform(0.2, 0.4);
    nlohmann::json motor = varied_motor(draw, MotorParams{}.La * draw.scale(0.5, 1.5));
    const double noise = draw.pick({0.0, 1e-4, 1e-3}) * (ts >= 0.01 ? 1.0 : 0.1);
    nlohmann::json events = nlohmann::json::parse(R"([{"t":0,"setpoint":1},{"t":5,"identification":true,"prbs":{"enabled":true}},
      {"t":25,"identification":false,"prbs":{"enabled":false}}])");
    if (!automatic) events.push_back({{"t", 26}, {"mode", "adaptive"}});
    events.push_back({{"t", 30}, {"plant", {{"Jm", motor["Jm"].get<double>() * factor}}}});
    for (const auto& [t, setpoint] : {std::pair{35, 2.0}, {50, 0.5}, {60, 1.5}}) {
      events.push_back({{"t", t}, {"setpoint", setpoint}});
    }
    const nlohmann::json doc = {{"sample_time", ts}, {"duration", 70}, {"mode", automatic ? "auto" : "pd"},
                                {"pole_placement", {{"zeta", 0.9}, {"wn", 4}, {"form", "2dof"}}},
                                {"plant", {{"motor", motor}, {"noise_std", noise}, {"seed", seed}}},
                                {"events", events}};
    CAPTURE(doc.dump());
    const Run r = run(doc.dump());
    CHECK_FALSE(r.summary.fault);
    // Against the PD alone on the same plant: where auto never handed over, the PD's own ringing
    // on the changed motor (64 % overshoot, 9.8 s to settle for one) is all there is.
    nlohmann::json pd_only = doc;
    pd_only["mode"] = "pd";
    pd_only["events"].erase(std::remove_if(pd_only["events"].begin(), pd_only["events"].end(),
                                           [](const nlohmann::json& e) { return e.contains("mode"); }),
                            pd_only["events"].end());
    const EndState end = end_state(r, 62.0);
    const EndState pd_end = end_state(run(pd_only.dump()), 62.0);
    CHECK(end.error < std::max(0.02, 2.0 * pd_end.error));
    CHECK(end.crossings <= std::max(2, pd_end.crossings));  // no sustained oscillation after the change
    CHECK(end.saturated <= pd_end.saturated);
    fell_back += !r.summary.fallbacks.empty();
  }
  MESSAGE("2: " << fell_back << " of 32 fell back");

  // 3: settings of the other gain sign (a negative PD) on motors that are not reversed, at 1 ms
  // to 0.1 s, with and without noise, in pd and auto: a fault within 3 s, 0 V from then on.
  int runaways = 0;
  for (int seed = 1; seed <= 16; ++seed) {
    Draws draw(3000 + seed);
    const nlohmann::json doc = {
        {"sample_time", draw.pick({0.001, 0.005, 0.01, 0.05, 0.1})}, {"duration", 30},
        {"mode", draw.pick({"auto", "pd"})}, {"pd", {{"kp", -0.5}, {"kd", -2.5}, {"alpha", 0.1}}},
        {"supervisor", {{"gain_sign", -1}}}, {"safety", {{"position_min", -50}, {"position_max", 50}}},
        {"pole_placement", {{"zeta", 0.9}, {"wn", 4}, {"form", "2dof"}}},
        {"plant", {{"motor", varied_motor(draw, MotorParams{}.La)}, {"noise_std", draw.pick({0.0, 1e-3, 1e-2})}, {"seed", seed}}},
        {"events", {{{"t", 0}, {"setpoint", draw.uniform(-2.0, 2.0)}},
                    {{"t", 5}, {"identification", true}, {"prbs", {{"enabled", true}}}}}}};
    CAPTURE(doc.dump());
    const Run r = run(doc.dump());
    REQUIRE(r.summary.fault);
    const std::string reason = r.summary.fault->reason;
    CHECK((reason == "runaway" || reason == "soft_limit" || reason == "plant_sign"));
    runaways += reason == "runaway";
    CHECK(r.summary.fault->t < 3.0);
    for (const Sample& s : r.samples) {
      if (s.t >= r.summary.fault->t - 1e-9) REQUIRE(s.u == 0.0);
    }
  }
  MESSAGE("3: " << runaways << " of 16 runaway faults, the others at the soft limits");

  // 4: at 1 kHz with 10-20 urad of noise on other motors, the estimates hold after the PRBS.
  for (int seed = 1; seed <= 4; ++seed) {
    Draws draw(4000 + seed);
    const nlohmann::json doc = {
        {"sample_time", 0.001}, {"duration", 120}, {"mode", "auto"}, {"estimator", {{"lambda", 0.999}}},
        {"pole_placement", {{"zeta", 0.9}, {"wn", 4}, {"form", "2dof"}}},
        {"plant", {{"motor", varied_motor(draw, MotorParams{}.La)}, {"noise_std", draw.pick({1e-5, 2e-5})}, {"seed", seed}}},
        {"events", nlohmann::json::parse(R"([{"t":0,"setpoint":1},
          {"t":1,"identification":true,"prbs":{"enabled":true,"amplitude":0.5,"divider":5}},
          {"t":30,"prbs":{"enabled":false}},{"t":110,"setpoint":2}])")}};
    CAPTURE(doc.dump());
    const Run r = run(doc.dump());
    REQUIRE(r.summary.adaptive_at);
    CHECK(drift(r, 110.0) < 0.05);
    REQUIRE(r.summary.steps.size() == 2);
    CHECK(r.summary.steps[1].settling_time.value_or(INFINITY) < 2.0);
    CHECK(r.summary.fallbacks.empty());
  }
}

TEST_CASE("the paper form at Ts 0.1 s is judged against its own overshoot, with and without a load (adversarial session)") {
  // Exact models: the paper form's zeros overshoot 63-79 % by design at Ts 0.1 s, where the
  // poles alone say 16 % (zeta 0.5) or nothing (zeta 1.5). Judged by the poles, one fell back
  // as its peak lasted two samples, the other not as it lasted one.
  for (const char* zeta : {"0.5", "1.5"}) {
    CAPTURE(zeta);
    const Run r = run(std::string(R"({"sample_time":0.1,"duration":60,"estimator":{"lambda":0.95},"mode":"auto",
      "pole_placement":{"zeta":)") + zeta + R"(,"wn":8,"form":"paper"},"events":[{"t":0,"setpoint":1.0},
      {"t":1,"identification":true,"prbs":{"enabled":true,"amplitude":0.3}},{"t":20,"prbs":{"enabled":false}},
      {"t":25,"setpoint":2.0},{"t":35,"setpoint":0.5},{"t":45,"setpoint":1.5}]})");
    CHECK(r.summary.fallbacks.empty());
    REQUIRE(r.summary.steps.size() == 4);
    for (std::size_t i = 1; i < 4; ++i) CHECK(r.summary.steps[i].overshoot_pct > 60.0);  // the design's own
  }
  // With a load: two fall-backs, the second final, left the PD 2.7 rad off; now none.
  const Run load = run(R"({"sample_time":0.1,"duration":80,"estimator":{"lambda":0.99},
    "pole_placement":{"zeta":0.7,"wn":4,"form":"paper"},"mode":"auto","events":[{"t":0,"setpoint":1.0},
    {"t":1,"identification":true,"prbs":{"enabled":true}},{"t":20,"prbs":{"enabled":false}},
    {"t":24,"plant":{"load_torque":-0.1}},{"t":25,"setpoint":2.0},{"t":35,"setpoint":0.5},{"t":45,"setpoint":1.5},
    {"t":60,"setpoint":1.0}]})");
  CHECK(load.summary.fallbacks.empty());
  CHECK(load.samples.back().active == ActiveController::adaptive);
  CHECK(std::abs(load.samples.back().y - 1.0) < 0.01);
}
