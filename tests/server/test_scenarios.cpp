// The shipped experiments, run through the headless runner: what each one is there to show.
#include <doctest/doctest.h>

#include "server/runner.hpp"

using namespace selftune;

namespace {

Experiment shipped(const std::string& name) {
  return load_experiment(std::string(SELFTUNE_SOURCE_DIR) + "/experiments/" + name + ".json");
}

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

  // The same run without the guards shows the failure they are for (ALGORITHMS.md section 3).
  Experiment unguarded = ex;
  auto strip = [](LoopSettings& s) {
    s.estimator.freeze_on_low_excitation = false;
    s.estimator.erls.trace_bound_factor = 1e12;
  };
  strip(unguarded.settings);
  for (auto& event : unguarded.events) strip(event.command.loop.settings);
  const RunSummary bad = run_experiment(unguarded);
  CHECK(bad.max_p_trace > 1e8);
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
