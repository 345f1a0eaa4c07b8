// The shipped experiments, run through the headless runner: what each one is there to show.
#include <doctest/doctest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <fstream>
#include <random>
#include <vector>

#include "core/loop.hpp"
#include "drivers/sim/sim_motor.hpp"
#include "server/experiment.hpp"
#include "server/runner.hpp"
#include "server/step_metrics.hpp"

using namespace selftune;

namespace {

Experiment shipped(const std::string& name) {
  return load_experiment(std::string(SELFTUNE_SOURCE_DIR) + "/experiments/" + name + ".json");
}

/// The mean of the last 10 readings (0.5 s at 50 ms): what a stick-slip cycle shows and 2 mrad
/// of white noise does not (0.6 mrad rms).
class TenSampleMean {
 public:
  /// Adds y and returns the mean of the last 10 (fewer at the start).
  double add(double y) {
    last_[count_ % last_.size()] = y;
    ++count_;
    const std::size_t n = std::min(count_, last_.size());
    double sum = 0.0;
    for (std::size_t i = 0; i < n; ++i) sum += last_[i];
    return sum / static_cast<double>(n);
  }

 private:
  std::array<double, 10> last_{};
  std::size_t count_ = 0;
};

}  // namespace

TEST_CASE("paper-identification: the paper's scenario, convergence times and final estimates") {
  const RunSummary s = run_experiment(shipped("paper-identification"));
  CHECK(s.samples == 601);
  REQUIRE(s.identification.size() == 1);
  CHECK(s.identification[0].t_start == doctest::Approx(5.0));
  CHECK(*s.identification[0].within_5pct == doctest::Approx(1.55));
  CHECK(*s.identification[0].within_2pct == doctest::Approx(2.30));
  CHECK(s.final_estimates[0] == doctest::Approx(-1.805670164).epsilon(1e-9));
  CHECK(s.final_estimates[1] == doctest::Approx(0.8056701064).epsilon(1e-9));
  CHECK(s.final_estimates[2] == doctest::Approx(0.04475371411).epsilon(1e-9));
  CHECK(s.final_estimates[3] == doctest::Approx(0.04303522631).epsilon(1e-9));
  CHECK(s.max_abs_u == doctest::Approx(3.0));
  CHECK(s.saturated_samples == 0);
  REQUIRE(s.converged_at);
  CHECK(*s.converged_at < 15.0);  // the supervisor's criterion, within 10 s of the start
}

TEST_CASE("adaptive-step: identification, hand-over and two clean steps in the 2dof form") {
  const RunSummary s = run_experiment(shipped("adaptive-step"));
  CHECK(s.final_mode == "adaptive");
  REQUIRE(s.steps.size() == 3);
  for (int i : {1, 2}) {
    const StepFigures& step = s.steps[i];
    INFO("step to " << step.to);
    CHECK(step.overshoot_pct < 1.0);
    REQUIRE(step.settling_time);
    CHECK(*step.settling_time < 2.0);
    CHECK(std::abs(step.steady_state_error) < 1e-6);
  }
  CHECK(s.final_relative_error_below(1e-3));
}

TEST_CASE("load-torque: PD keeps a steady-state error, the pole-placement PID removes it") {
  std::vector<Sample> samples;
  const RunSummary s = run_experiment(shipped("load-torque"), [&](const Sample& x) { samples.push_back(x); });
  const MotorParams m;
  const double pd_error = m.Ra * 0.01 / (m.Km * 0.5);  // Ra TL / (Km Kp) = 0.27 rad
  const Sample& before_handover = samples[static_cast<std::size_t>(39.95 / 0.05)];
  CHECK(before_handover.active == ActiveController::pd);
  CHECK(before_handover.r - before_handover.y == doctest::Approx(pd_error).epsilon(1e-6));
  const Sample& last = samples.back();
  CHECK(last.active == ActiveController::adaptive);
  CHECK(std::abs(last.r - last.y) < 1e-6);
  CHECK(last.u == doctest::Approx(m.Ra * 0.01 / m.Km).epsilon(1e-6));  // holds the load's voltage
  CHECK(s.final_mode == "adaptive");
}

TEST_CASE("inertia-change: doubling Jm is re-identified while the loop stays adaptive") {
  std::vector<Sample> samples;
  const RunSummary s = run_experiment(shipped("inertia-change"), [&](const Sample& x) { samples.push_back(x); });
  REQUIRE(s.identification.size() == 2);
  CHECK(s.identification[1].t_start == doctest::Approx(30.0));
  REQUIRE(s.identification[1].within_2pct);
  CHECK(*s.identification[1].within_2pct < 10.0);
  CHECK(s.identification[1].final_relative_error < 1e-3);
  MotorParams heavier;
  heavier.Jm = 0.0038;
  const DiscreteModel truth = zoh_transfer_function(heavier, 0.05);
  CHECK(s.final_estimates[0] == doctest::Approx(truth.den[1]).epsilon(1e-3));
  CHECK(s.final_estimates[2] == doctest::Approx(truth.num[1]).epsilon(1e-3));
  for (std::size_t n = static_cast<std::size_t>(30.0 / 0.05); n < samples.size(); ++n) {
    REQUIRE(samples[n].active == ActiveController::adaptive);
    REQUIRE(std::abs(samples[n].y - 1.0) < 0.5);  // the PRBS moves it, nothing runs away
  }
}

TEST_CASE("windup-guard: ten minutes without excitation, with noise: bounded, and the next step is clean") {
  const Experiment ex = shipped("windup-guard");
  const RunSummary guarded = run_experiment(ex);
  CHECK(guarded.max_p_trace <= 4000.0 * (1 + 1e-12));  // never above P(0)
  CHECK(guarded.max_abs_estimate < 2.0);
  CHECK(guarded.final_mode == "adaptive");
  REQUIRE(guarded.steps.size() == 2);
  CHECK(guarded.steps[1].overshoot_pct < 1.0);
  REQUIRE(guarded.steps[1].settling_time);
  CHECK(*guarded.steps[1].settling_time < 2.0);
  // Estimates stay near the truth: the noise floor of ARX with lambda = 0.95 at 1 mrad.
  CHECK(guarded.final_relative_error_below(0.15));

  // The same run without the guards shows the failure they are for (docs/algorithms.md section 3).
  Experiment unguarded = ex;
  auto strip = [](LoopSettings& s) {
    s.estimator.freeze_on_low_excitation = false;
    s.estimator.freeze_on_no_response = false;
    s.estimator.erls.trace_bound_factor = 1e12;
  };
  strip(unguarded.settings);
  for (auto& event : unguarded.events) strip(event.command.loop.settings);
  const RunSummary bad = run_experiment(unguarded);
  CHECK(bad.max_p_trace > 1e7);  // 2500 times P(0)
  CHECK(bad.max_abs_estimate > 10.0);
}

TEST_CASE("long-run: a simulated hour at 1 kHz with noise and no excitation stays bounded") {
  const RunSummary s = run_experiment(shipped("long-run"));
  CHECK(s.samples == 3'600'001);
  CHECK(s.max_abs_u <= 10.0);
  CHECK(s.max_abs_estimate < 10.0);
  CHECK(s.max_p_trace <= 1e4 * 4 / 1e-3);  // never beyond the trace bound
  CHECK(std::isfinite(s.final_p_trace));
  CHECK(s.final_mode == "adaptive");
  REQUIRE(s.steps.size() == 3);
  for (int i : {1, 2}) {  // the steps after 30 and 60 minutes without excitation
    INFO("step at " << s.steps[i].t);
    CHECK(s.steps[i].overshoot_pct < 1.0);
    REQUIRE(s.steps[i].settling_time);
    CHECK(*s.steps[i].settling_time < 3.0);
    CHECK(std::abs(s.steps[i].steady_state_error) < 1e-3);
  }
}

namespace {

struct IdentCounts {
  int updating = 0, frozen = 0, no_response = 0;
  RunSummary summary;
};

/// PD holds 1 rad; identification with a PRBS of `amplitude` from 5 s to 25 s.
IdentCounts identify_with_prbs(const nlohmann::json& plant, double amplitude, bool guard = true) {
  const nlohmann::json document = {
      {"duration", 25},
      {"mode", "pd"},
      {"plant", plant},
      {"estimator", {{"freeze_on_no_response", guard}}},
      {"events",
       {{{"t", 0}, {"setpoint", 1.0}},
        {{"t", 5}, {"identification", true}, {"prbs", {{"enabled", true}, {"amplitude", amplitude}}}}}}};
  IdentCounts counts;
  counts.summary = run_experiment(parse_experiment(document), [&](const Sample& s) {
    if (s.t < 6.0) return;  // the first second: the measures are still filling
    counts.updating += s.ident == IdentState::updating;
    counts.frozen += s.ident == IdentState::frozen;
    counts.no_response += s.ident == IdentState::no_response;
  });
  return counts;
}

}  // namespace

TEST_CASE("estimator.freeze_on_no_response: a PRBS that does not move the motor freezes identification and says so") {
  // Static friction of 0.06 N m: break-away at 0.1 + 0.06 Ra / Km = 0.91 V, beyond the PD's
  // 0.2 V, the PRBS's 0.3 V and what the sensor noise adds through the derivative: it never moves.
  const nlohmann::json stalled = {{"preset", "lab-servo"}, {"friction", {{"static", 0.06}, {"coulomb", 0.046}}}};
  const IdentCounts stuck = identify_with_prbs(stalled, 0.3);
  MESSAGE("stalled lab servo, 0.3 V PRBS: " << stuck.updating << " updates, " << stuck.no_response
                                            << " samples without response");
  CHECK(stuck.updating == 0);
  CHECK(stuck.no_response == 381);
  // Without the guard the same run fits a model to noise.
  const IdentCounts unguarded = identify_with_prbs(stalled, 0.3, false);
  CHECK(unguarded.no_response == 0);
  CHECK(unguarded.updating == 381);
  const auto error = [](const IdentCounts& c) {
    return relative_parameter_error(c.summary.final_estimates, c.summary.true_parameters, 2);
  };
  MESSAGE("final relative parameter error: " << error(stuck) << " with the guard, " << error(unguarded) << " without");
  CHECK(error(unguarded) > 1.0);

  // The preset itself at 0.3 V: at the edge of break-away (PD 0.2 V + PRBS 0.3 V + noise through
  // the derivative), it slips now and then; only the samples that move it update.
  const IdentCounts edge = identify_with_prbs({{"preset", "lab-servo"}}, 0.3);
  MESSAGE("lab servo, 0.3 V PRBS: " << edge.updating << " updates, " << edge.no_response << " without response");
  CHECK(edge.no_response > 0.5 * 381);
  // 1.5 V moves it all the time: identification runs.
  const IdentCounts moving = identify_with_prbs({{"preset", "lab-servo"}}, 1.5);
  MESSAGE("lab servo, 1.5 V PRBS: " << moving.updating << " updates, " << moving.no_response << " without response");
  CHECK(moving.updating >= 0.95 * 381);

  // An ideal motor with 10 mrad of sensor noise moves under the PRBS, but its closed-loop
  // increments change sign with the PRBS and agree weakly: the guard holds a few samples after
  // the PRBS starts from rest. Why it is off by default.
  const IdentCounts noisy = identify_with_prbs({{"noise_std", 0.01}, {"seed", 5}}, 0.3);
  MESSAGE("ideal motor, 10 mrad noise, 0.3 V PRBS: " << noisy.updating << " updates, " << noisy.no_response
                                                     << " without response");
  CHECK(noisy.no_response < 0.1 * 381);
  CHECK(identify_with_prbs({{"noise_std", 0.01}, {"seed", 5}}, 0.3, false).no_response == 0);  // off: never
  // Nor on the noiseless paper motor.
  CHECK(identify_with_prbs(nlohmann::json::object(), 0.3).no_response == 0);
}

TEST_CASE("the response measure: -0.27 for white noise alone, near +1 for smooth motion, -1 for none") {
  LoopSettings settings;
  settings.identification = true;
  settings.mode = Mode::off;
  SelfTuningLoop<2> noise_only(settings), moving(settings), still(settings);
  std::mt19937_64 rng(7);
  std::normal_distribution<double> noise(0.0, 0.002);
  double mean_noise = 0.0, mean_moving = 0.0;
  const int count = 20000;
  for (int n = 0; n < count; ++n) {
    mean_noise += noise_only.step(1.0 + noise(rng)).response / count;
    mean_moving += moving.step(0.3 * std::sin(0.05 * n)).response / count;
    if (n == count - 1) CHECK(still.step(1.0).response == doctest::Approx(-1.0));
    else still.step(1.0);
  }
  MESSAGE("mean response: white noise " << mean_noise << ", a slow sine " << mean_moving);
  // Increments of white noise are bivariate normal, correlation -1/2, equal variances: with
  // (a, b) = r (cos t, sin t), 2ab / (a^2 + b^2) = sin 2t, whose mean is (1 - sqrt(1 - rho^2)) / rho.
  CHECK(mean_noise == doctest::Approx((1.0 - std::sqrt(0.75)) / -0.5).epsilon(0.05));
  CHECK(mean_moving > 0.9);  // -1 for a few samples at each turn of the sine
}

TEST_CASE("lab-servo-adaptive-step: the auto PRBS finds the break-away, auto hands over within 30 s, steps settle in 3 s and the hold does not hunt") {
  // The preset breaks away at 0.505 V (docs/simulator.md); the paper's 0.3 V PRBS does not move it.
  constexpr double kBreakAway = 0.505;
  int meeting_all = 0;  // seeds whose steady error is also within 10 mrad
  for (std::uint64_t seed = 1; seed <= 10; ++seed) {
    CAPTURE(seed);
    Experiment ex = shipped("lab-servo-adaptive-step");
    ex.plant.seed = seed;
    std::optional<double> first_update_amplitude, first_update_y, handover;
    int held_before_update = 0;
    double max_amplitude = 0.0;
    // After the last step has settled (50-100 s): the extremes of the 10-sample mean.
    TenSampleMean mean_y;
    double hold_min = INFINITY, hold_max = -INFINITY;
    const RunSummary s = run_experiment(ex, [&](const Sample& x) {
      max_amplitude = std::max(max_amplitude, x.prbs_amplitude);
      if (x.ident == IdentState::updating && !first_update_amplitude) {
        first_update_amplitude = x.prbs_amplitude;
        first_update_y = x.y;
      }
      if (x.ident == IdentState::no_response && !first_update_amplitude) ++held_before_update;
      if (x.active == ActiveController::adaptive && !handover) handover = x.t;
      const double mean = mean_y.add(x.y);
      if (x.t >= 50.0) {
        hold_min = std::min(hold_min, mean);
        hold_max = std::max(hold_max, mean);
      }
    });
    REQUIRE(first_update_amplitude);
    // Raised from 0.3 V at least once, and nothing is fitted before the motor moves (the PD's
    // own output adds to the PRBS, so it may move just below the break-away voltage).
    CHECK(*first_update_amplitude > 0.3);
    CHECK(std::abs(*first_update_y) > 0.05);
    CHECK(*first_update_amplitude < 1.5 * 1.5 * kBreakAway);  // and the amplitude stops rising once it moves
    CHECK(held_before_update > 60);  // at least the first window: 0.3 V does not move it
    CHECK(max_amplitude <= ex.settings.prbs.max_amplitude);
    REQUIRE(handover);
    CHECK(*handover <= 30.0);
    REQUIRE(s.adaptive_at);
    CHECK(*s.adaptive_at == *handover);
    std::int64_t ident_total = 0;
    for (std::int64_t count : s.ident_samples) ident_total += count;
    CHECK(ident_total == s.samples);
    CHECK(s.ident_samples[static_cast<std::size_t>(IdentState::no_response)] >= held_before_update);
    REQUIRE(s.steps.size() == 3);
    bool steady_within_10_mrad = true;
    for (std::size_t i = 1; i < s.steps.size(); ++i) {
      CAPTURE(i);
      CHECK(s.steps[i].overshoot_pct <= 5.0);
      REQUIRE(s.steps[i].settling_time);
      CHECK(*s.steps[i].settling_time <= 3.0);  // the 2 % band is 20 mrad: max(2 %, 10 mrad)
      // The hold ends beyond 1.5 bands (docs/algorithms.md section 9): a slip under it (seed 2)
      // can leave up to that; 10 mrad is the figure on 79 of 80 seeds.
      CHECK(std::abs(s.steps[i].steady_state_error) <= 1.5 * ex.settings.pole_placement.hold_band);
      steady_within_10_mrad = steady_within_10_mrad && std::abs(s.steps[i].steady_state_error) <= 0.010;
    }
    meeting_all += steady_within_10_mrad ? 1 : 0;
    CHECK(hold_max - hold_min <= 0.020);
    CHECK(s.holding_samples > 0);
    REQUIRE(s.final_friction);
    CHECK((*s.final_friction)[0] < 0.5);  // under the break-away: the compensation never pushes past it
  }
  CHECK(meeting_all >= 9);
}

TEST_CASE("lab-servo-identification: under the PD the fit finds the integrator and the gain sign, and converges within 25 s") {
  for (std::uint64_t seed = 1; seed <= 3; ++seed) {
    CAPTURE(seed);
    Experiment ex = shipped("lab-servo-identification");
    ex.plant.seed = seed;
    const RunSummary s = run_experiment(ex);
    REQUIRE(s.converged_at);
    CHECK(*s.converged_at <= 25.0);
    const std::vector<double>& t = s.final_estimates;
    CHECK(std::abs(1.0 + t[0] + t[1]) < 0.005);  // A(1) = 0: the position's integrator
    CHECK(t[2] + t[3] > 0.0);
    CHECK(s.final_friction);
    CHECK_FALSE(s.fault);
  }
}

TEST_CASE("lab-servo-load-change: a load beyond static friction is rejected, the steps against it settle, and the hold does not cycle") {
  for (std::uint64_t seed = 1; seed <= 5; ++seed) {
    CAPTURE(seed);
    Experiment ex = shipped("lab-servo-load-change");
    ex.plant.seed = seed;
    TenSampleMean mean_y;
    double tail_min = INFINITY, tail_max = -INFINITY, back_by_60 = INFINITY;
    const RunSummary s = run_experiment(ex, [&](const Sample& x) {
      const double mean = mean_y.add(x.y);
      if (x.t >= 59.0 && x.t < 60.0) back_by_60 = std::min(back_by_60, -std::abs(mean - 0.5));
      if (x.t >= 85.0) {
        tail_min = std::min(tail_min, mean);
        tail_max = std::max(tail_max, mean);
      }
    });
    CHECK_FALSE(s.fault);
    CHECK(s.final_mode == "adaptive");
    CHECK(-back_by_60 <= 0.02);  // the 0.05 N m load (at 40 s) is rejected before the next step
    REQUIRE(s.steps.size() == 3);
    for (std::size_t i = 1; i < s.steps.size(); ++i) {
      CAPTURE(i);
      CHECK(s.steps[i].overshoot_pct <= 5.0);  // 0.3-1.8 % on seeds 1-10
      REQUIRE(s.steps[i].settling_time);
      CHECK(*s.steps[i].settling_time <= 3.0);  // 1.15-2.1 s
    }
    CHECK(tail_max - tail_min <= 0.02);
    CHECK(std::abs(0.5 - tail_max) <= 0.02);
  }
}

TEST_CASE("lab-servo-adaptive-step without the hold: the integral action hunts against static friction") {
  // What the hold is there for, on two seeds where the cycle is large without it (hunting
  // 23-38 mrad on 8 of seeds 1-10; seed 1, which hunted before the excitation's noise floor,
  // now holds within 4 mrad).
  for (std::uint64_t seed : {3, 5}) {
    CAPTURE(seed);
    Experiment ex = shipped("lab-servo-adaptive-step");
    ex.plant.seed = seed;
    // Every event carries the whole settings it leaves the loop with.
    const auto without_hold = [](LoopSettings& settings) {
      settings.pole_placement.hold_band = 0.0;
      settings.pole_placement.friction_compensation = false;
      settings.estimator.friction_model = false;
    };
    without_hold(ex.settings);
    for (ExperimentEvent& event : ex.events) without_hold(event.command.loop.settings);
    TenSampleMean mean_y;
    double hold_min = INFINITY, hold_max = -INFINITY;
    run_experiment(ex, [&](const Sample& x) {
      const double mean = mean_y.add(x.y);
      if (x.t >= 50.0) {
        hold_min = std::min(hold_min, mean);
        hold_max = std::max(hold_max, mean);
      }
    });
    CHECK(hold_max - hold_min > 0.020);
  }
}

TEST_CASE("the same lab servo with the paper's fixed 0.3 V PRBS: nothing moves, so nothing is identified") {
  Experiment ex = shipped("lab-servo-adaptive-step");
  ex.events[0].command.loop.settings.prbs.auto_amplitude = false;
  ex.events[0].command.loop.settings.prbs.config.amplitude = 0.3;
  double y_min = INFINITY, y_max = -INFINITY;
  run_experiment(ex, [&](const Sample& x) {
    if (x.t > 5.0 && x.t < 25.0) {
      y_min = std::min(y_min, x.y);
      y_max = std::max(y_max, x.y);
    }
    if (x.t < 25.0) CHECK(x.prbs_amplitude == 0.3);
  });
  CHECK(y_max - y_min < 0.02);  // within noise and one slip: the PRBS alone does not move it
}

TEST_CASE("a stalled motor in a batch run: sensor_stuck after stuck_after s of saturated output, as serve detects it") {
  // The lab servo breaks away at 0.5 V; a 0.3 V limit saturates the PD and the motor never
  // moves. Without noise the converter reads the same value every sample.
  const nlohmann::json document = {{"duration", 3},
                                   {"setpoint", 1},
                                   {"voltage_limit", 0.3},
                                   {"plant", {{"preset", "lab-servo"}, {"noise_std", 0}}},
                                   {"safety", {{"stuck_after", 1}}}};
  std::vector<Sample> samples;
  const RunSummary s = run_experiment(parse_experiment(document), [&](const Sample& x) { samples.push_back(x); });
  REQUIRE(s.fault);
  CHECK(s.fault->reason == "sensor_stuck");
  // Sample 0 has no reading before it; samples 1..20 repeat it: 20 Ts = 1 s.
  CHECK(s.fault->sample == 20);
  CHECK(s.samples == 61);
  REQUIRE(samples.size() == 61);
  for (const Sample& x : samples) {
    CAPTURE(x.n);
    if (x.n < 20) {
      CHECK(x.u == 0.3);
      CHECK_FALSE(x.held);
    } else {
      CHECK(x.u == 0.0);  // the faulting sample too: the check runs before its output leaves
      CHECK(x.held);
    }
  }
  CHECK(s.saturated_samples == 21);  // that sample was computed saturated, and sent at 0 V

  // Not saturated (the limit above the break-away voltage, the motor moves): no fault.
  nlohmann::json moving = document;
  moving["voltage_limit"] = 10;
  CHECK_FALSE(run_experiment(parse_experiment(moving)).fault);
}

namespace {

/// adaptive-step with white sensor noise of 10 mrad (plant seed `seed`) and the given estimator
/// settings, as `selftune run` runs the file with {"plant": {"noise_std": 0.01, "seed": seed},
/// "estimator": estimator, "pole_placement": {"observer_pole": observer_pole}} added. `quiet_handover`: the noise and the identification stop at the
/// hand-over (t = 30 s), so that the steps show the controller designed from the estimate
/// identified under noise, and not the noise that controller passes on to the motor.
struct NoisyAdaptiveStep {
  RunSummary summary;
  std::vector<Sample> samples;
  double window_error = 0.0;  ///< mean relative parameter error over 5 s <= t < 25 s (the PRBS)
};

NoisyAdaptiveStep noisy_adaptive_step(std::uint64_t seed, const nlohmann::json& estimator, bool quiet_handover = false,
                                      double observer_pole = 0.0) {
  nlohmann::json document =
      nlohmann::json::parse(std::ifstream(std::string(SELFTUNE_SOURCE_DIR) + "/experiments/adaptive-step.json"));
  document["plant"] = {{"noise_std", 0.01}, {"seed", seed}};
  document["estimator"] = estimator;
  document["pole_placement"]["observer_pole"] = observer_pole;
  if (quiet_handover) {
    for (auto& event : document["events"]) {
      if (event["t"] == 30) {
        event["plant"] = {{"noise_std", 0.0}};
        event["identification"] = false;
      }
    }
  }
  NoisyAdaptiveStep out;
  out.summary = run_experiment(parse_experiment(document), [&](const Sample& s) { out.samples.push_back(s); });
  int window = 0;
  for (const Sample& s : out.samples) {
    if (s.t < 5.0 - 1e-9 || s.t >= 25.0 - 1e-9) continue;
    out.window_error += relative_parameter_error({s.theta.begin(), s.theta.begin() + 4}, out.summary.true_parameters, 2);
    ++window;
  }
  out.window_error /= window;
  return out;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
}

}  // namespace

TEST_CASE("the summary's step figures on the true angle: a second simulator fed the run's voltages agrees") {
  nlohmann::json document =
      nlohmann::json::parse(std::ifstream(std::string(SELFTUNE_SOURCE_DIR) + "/experiments/adaptive-step.json"));
  document["plant"] = {{"noise_std", 0.01}, {"seed", 4}};
  const Experiment experiment = parse_experiment(document);
  std::vector<Sample> samples;
  const RunSummary summary = run_experiment(experiment, [&](const Sample& s) { samples.push_back(s); });
  REQUIRE(summary.true_angle_steps.size() == summary.steps.size());
  // The simulator is deterministic: the same settings and seed, fed the logged voltages, go
  // through the same states, and its angle is what the sensor was reading.
  SimMotor replica(experiment.plant, experiment.settings.sample_time);
  StepTracker reference(experiment.settings.setpoint, experiment.settings.sample_time);
  for (const Sample& s : samples) {
    CHECK(replica.read() == s.y);
    Sample motor = s;
    motor.y = replica.output_angle();
    reference.observe(motor);
    replica.write(s.u);
  }
  reference.finish();
  REQUIRE(reference.steps().size() == summary.steps.size());
  for (std::size_t i = 0; i < summary.steps.size(); ++i) {
    CAPTURE(i);
    const StepFigures& got = summary.true_angle_steps[i];
    CHECK(got.overshoot_pct == reference.steps()[i].overshoot_pct);
    CHECK(got.settling_time == reference.steps()[i].settling_time);
    CHECK(got.steady_state_error == reference.steps()[i].steady_state_error);
    // Not the reading's figures: those carry the noise.
    CHECK(got.steady_state_error != summary.steps[i].steady_state_error);
  }
  CHECK(to_json(summary)["steps"][1].contains("true_angle"));
  // A reading that is the angle (no noise, bias, quantization or dead band): no second set.
  const RunSummary quiet = run_experiment(shipped("adaptive-step"));
  CHECK(quiet.true_angle_steps.empty());
  CHECK_FALSE(to_json(quiet)["steps"][1].contains("true_angle"));
}

TEST_CASE("adaptive-step with 10 mrad of sensor noise: iv halves the ERLS parameter error, the adaptive steps settle") {
  std::vector<double> erls_error, iv_error;
  for (std::uint64_t seed = 1; seed <= 10; ++seed) {
    CAPTURE(seed);
    const NoisyAdaptiveStep erls = noisy_adaptive_step(seed, {{"method", "erls"}});
    const NoisyAdaptiveStep iv = noisy_adaptive_step(seed, {{"method", "iv"}});
    erls_error.push_back(erls.window_error);
    iv_error.push_back(iv.window_error);
    // The identification is over at 25 s: the quiet hand-over changes nothing before 30 s.
    const NoisyAdaptiveStep erls_quiet = noisy_adaptive_step(seed, {{"method", "erls"}}, true);
    const NoisyAdaptiveStep iv_quiet = noisy_adaptive_step(seed, {{"method", "iv"}}, true);
    CHECK(iv_quiet.window_error == iv.window_error);
    REQUIRE(iv_quiet.summary.steps.size() == 3);
    const auto settling = [](const RunSummary& s, int i) { return s.steps[i].settling_time.value_or(INFINITY); };
    MESSAGE("seed " << seed << ": window error erls " << erls.window_error << ", iv " << iv.window_error
                    << "; adaptive steps settle in erls " << settling(erls_quiet.summary, 1) << ", "
                    << settling(erls_quiet.summary, 2) << " s, iv " << settling(iv_quiet.summary, 1) << ", "
                    << settling(iv_quiet.summary, 2) << " s (with the noise on, on the reading: erls "
                    << settling(erls.summary, 1) << ", " << settling(erls.summary, 2) << " s, iv "
                    << settling(iv.summary, 1) << ", " << settling(iv.summary, 2) << " s)");
    for (int i : {1, 2}) {
      CHECK(settling(iv_quiet.summary, i) <= 3.0);
      CHECK(iv_quiet.summary.steps[i].overshoot_pct < 1.0);
    }
  }
  MESSAGE("median window error: erls " << median(erls_error) << ", iv " << median(iv_error) << ", ratio "
                                       << median(iv_error) / median(erls_error));
  CHECK(median(iv_error) < 0.5 * median(erls_error));
}

TEST_CASE("adaptive-step with 10 mrad of sensor noise throughout: with the observer poles at 0.5 the motor settles in 3 s") {
  // The paper's observer at the origin gives the controller 49 V/rad at the Nyquist frequency:
  // the noise shakes the motor by more than the 2 % band. At 0.5 the gain is 7 V/rad and the
  // designed response is kept (2dof, T = t0 Ao). Figures on the true angle: the reading's own
  // noise (10 mrad rms) leaves a 20 mrad band on most of the samples whatever the controller.
  double worst_at_origin = 0.0;
  for (std::uint64_t seed = 1; seed <= 10; ++seed) {
    CAPTURE(seed);
    const RunSummary origin = noisy_adaptive_step(seed, {{"method", "iv"}}).summary;
    const RunSummary observer = noisy_adaptive_step(seed, {{"method", "iv"}}, false, 0.5).summary;
    REQUIRE(observer.true_angle_steps.size() == 3);
    REQUIRE(origin.true_angle_steps.size() == 3);
    for (int i : {1, 2}) {
      CAPTURE(i);
      const StepFigures& motor = observer.true_angle_steps[i];
      MESSAGE("seed " << seed << " step " << i << ": settles in " << motor.settling_time.value_or(INFINITY)
                      << " s, overshoot " << motor.overshoot_pct << " % (observer at the origin: "
                      << origin.true_angle_steps[i].settling_time.value_or(INFINITY) << " s)");
      CHECK(motor.settling_time.value_or(INFINITY) <= 3.0);
      CHECK(motor.overshoot_pct <= 5.0);
      CHECK(std::abs(motor.steady_state_error) <= 0.01);
      worst_at_origin = std::max(worst_at_origin, origin.true_angle_steps[i].settling_time.value_or(INFINITY));
    }
  }
  CHECK(worst_at_origin > 5.0);  // why the setting exists: at the origin some steps never settle
}

TEST_CASE("the estimates' deviations match their spread over 100 noisy runs, for erls and iv") {
  // adaptive-step with 10 mrad of noise, seeds 1..100: the estimate and its predicted deviation
  // at t = 25 s, the end of the PRBS.
  for (const std::string method : {"erls", "iv"}) {
    constexpr int kRuns = 100;
    std::array<std::vector<double>, 4> estimates;
    std::array<double, 4> predicted_square{};
    for (std::uint64_t seed = 1; seed <= kRuns; ++seed) {
      const NoisyAdaptiveStep run = noisy_adaptive_step(seed, {{"method", method}});
      const Sample& end = run.samples[static_cast<std::size_t>(25.0 / 0.05)];
      for (int i = 0; i < 4; ++i) {
        estimates[i].push_back(end.theta[i]);
        predicted_square[i] += end.theta_std[i] * end.theta_std[i] / kRuns;
      }
    }
    for (int i = 0; i < 4; ++i) {
      double mean = 0.0, square = 0.0;
      for (double v : estimates[i]) mean += v / kRuns;
      for (double v : estimates[i]) square += (v - mean) * (v - mean) / (kRuns - 1);
      const double ratio = std::sqrt(predicted_square[i]) / std::sqrt(square);
      MESSAGE(method << " parameter " << i << ": predicted deviation " << std::sqrt(predicted_square[i])
                     << ", spread over the runs " << std::sqrt(square) << ", ratio " << ratio);
      CHECK(ratio > 0.8);
      CHECK(ratio < 1.6);
    }
  }
}

TEST_CASE("supervisor.converge_max_std: converged also needs every deviation below the fraction; 0 is the old test") {
  const auto with_max_std = [](const std::string& name, double max_std) {
    Experiment ex = shipped(name);
    ex.settings.supervisor.converge_max_std = max_std;
    for (auto& event : ex.events) event.command.loop.settings.supervisor.converge_max_std = max_std;
    return run_experiment(ex);
  };
  const RunSummary paper = run_experiment(shipped("paper-identification"));
  REQUIRE(paper.converged_at);
  // 5 %: the paper scenario's estimate is that well known when it stops moving.
  CHECK(with_max_std("paper-identification", 0.05).converged_at == paper.converged_at);
  // 0.5 %: the early residuals, forgotten at lambda^n, keep sigma^2 up for another 4.65 s.
  const RunSummary strict = with_max_std("paper-identification", 0.005);
  REQUIRE(strict.converged_at);
  CHECK(*strict.converged_at == doctest::Approx(*paper.converged_at + 4.65));
  // With 1 mrad of noise the b's stay uncertain by more than 2 %: mode auto never hands over.
  CHECK(run_experiment(shipped("windup-guard")).final_mode == "adaptive");
  const RunSummary noisy = with_max_std("windup-guard", 0.02);
  CHECK_FALSE(noisy.converged_at);
  CHECK(noisy.final_mode == "pd");
}

TEST_CASE("iv without external excitation: its freeze measures the instrument's input, so noise alone does not move it") {
  // The instrument's loop is driven by the setpoint and the PRBS only: once both are still it
  // carries nothing, and an update would follow the noise the feedback puts into u. windup-guard
  // (10 minutes, 1 mrad) and long-run (an hour at 1 kHz, 10 urad) with method iv.
  for (const std::string name : {"windup-guard", "long-run"}) {
    CAPTURE(name);
    Experiment ex = shipped(name);
    ex.settings.estimator.method = EstimatorMethod::iv;
    for (auto& event : ex.events) event.command.loop.settings.estimator.method = EstimatorMethod::iv;
    double p_after_excitation = 0.0;  // the largest P trace once the PRBS is off (t >= 30 s)
    const RunSummary s = run_experiment(ex, [&](const Sample& sample) {
      if (sample.t >= 30.0) p_after_excitation = std::max(p_after_excitation, sample.p_trace);
    });
    MESSAGE(name << " with iv: final relative error " << relative_parameter_error(s.final_estimates, s.true_parameters, 2)
                 << ", max P trace " << s.max_p_trace << " (after the PRBS " << p_after_excitation << "), final mode "
                 << s.final_mode);
    // Never above P(0) once only noise is left. Under long-run's PRBS at 1 kHz the iv estimate
    // goes bad, the running adaptive law keeps its last good controller, and iv's P (not bound
    // to decrease, its instrument being the loop's own) reaches 4.4 P(0) before 30 s.
    CHECK(p_after_excitation <= 4000.0 * (1 + 1e-12));
    CHECK(s.max_p_trace <= 5.0 * 4000.0);
    // long-run's iv estimate is 64 % off at the end of the PRBS (its instrument's model is poor
    // at 1 kHz): most of its designs are refused (not_robust, unstable_controller) and the PD,
    // with its 16 % overshoot, may keep the loop at a step. windup-guard's is good and runs.
    const bool adaptive = name == "windup-guard";
    if (adaptive) CHECK(s.final_mode == "adaptive");
    for (std::size_t i = 1; i < s.steps.size(); ++i) {
      REQUIRE(s.steps[i].settling_time);
      CHECK(*s.steps[i].settling_time < 2.0);
      CHECK(s.steps[i].overshoot_pct < (adaptive ? 1.0 : 17.0));
    }
  }
}

TEST_CASE("a step's noise is the RMS second difference of y over its last second, over sqrt 6") {
  const double Ts = 0.01;
  auto noise_of = [Ts](auto y_of) {
    StepTracker tracker(0.0, Ts);
    Sample s;
    for (int n = 0; n < 300; ++n) {
      s.t = n * Ts;
      s.r = 1.0;
      s.y = y_of(n);
      tracker.observe(s);
    }
    tracker.finish();
    REQUIRE(tracker.steps().size() == 1);
    return tracker.steps()[0];
  };
  // Two samples have no second difference: unknown, not 0.
  {
    StepTracker tracker(0.0, Ts);
    Sample s;
    s.r = 1.0;
    for (int n = 0; n < 2; ++n) {
      s.t = n * Ts;
      tracker.observe(s);
    }
    tracker.finish();
    CHECK(std::isnan(tracker.steps().at(0).noise));
  }
  // Smooth motion is not noise: a ramp has no second difference, a parabola a constant one.
  CHECK(noise_of([&](int n) { return 0.5 * n * Ts; }).noise < 1e-15);
  const double parabola = noise_of([&](int n) { return 3.0 * (n * Ts) * (n * Ts); }).noise;
  CHECK(std::abs(parabola - 6.0 * Ts * Ts / std::sqrt(6.0)) < 1e-12);  // d2 = 2 * 3 Ts^2
  // y alternating 1 +- a over the last second: d2 = +-4a.
  const StepFigures alternating = noise_of([](int n) { return n < 150 ? 1.0 : 1.0 + (n % 2 == 0 ? 0.004 : -0.004); });
  CHECK(std::abs(alternating.noise - 4 * 0.004 / std::sqrt(6.0)) < 1e-12);
  CHECK(std::abs(alternating.steady_state_error) < 1e-12);
  // White noise of standard deviation sigma: sigma on average. One estimate from 100 samples
  // spreads by about 10 %; the mean of 20 by about 2.2 %.
  std::uint64_t state = 12345;
  auto gaussian = [&state]() {  // Box-Muller on a splitmix64 stream
    auto next = [&state]() {
      std::uint64_t z = (state += 0x9E3779B97F4A7C15ull);
      z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
      z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
      return static_cast<double>((z ^ (z >> 31)) >> 11) * 0x1.0p-53;
    };
    return std::sqrt(-2.0 * std::log(1.0 - next())) * std::cos(2.0 * M_PI * next());
  };
  double mean = 0.0;
  for (int run = 0; run < 20; ++run) mean += noise_of([&](int) { return 1.0 + 0.002 * gaussian(); }).noise / 20.0;
  CHECK(mean > 0.93 * 0.002);
  CHECK(mean < 1.07 * 0.002);
}
