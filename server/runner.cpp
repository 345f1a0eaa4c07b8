#include "server/runner.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "core/loop.hpp"
#include "core/safety_monitor.hpp"
#include "server/batch_plant.hpp"
#include "server/step_metrics.hpp"

namespace selftune {

using nlohmann::json;

namespace {

/// The plant's true parameters, empty when they are unknown.
std::vector<double> truth_for_order(const BatchPlant& plant, int order) {
  const std::optional<DiscreteModel> known = plant.true_model();
  if (!known) return {};
  const DiscreteModel& model = *known;
  std::vector<double> truth;
  for (int k = 1; k <= order; ++k) truth.push_back(model.den[k]);
  for (int k = 1; k <= order; ++k) truth.push_back(model.num[k]);
  return truth;
}

/// What tripped a safety check, for the summary: the reading and the limit it broke.
std::string describe_safety_fault(FaultReason reason, double y, double last_y, const SafetyConfig& limits, double Ts) {
  using detail::format_value;
  switch (reason) {
    case FaultReason::soft_limit:
      return "y = " + format_value(y) + " rad is outside safety.position_min .. safety.position_max [" +
             format_value(limits.position_min) + ", " + format_value(limits.position_max) + "]";
    case FaultReason::sensor_jump:
      return "y jumped from " + format_value(last_y) + " to " + format_value(y) + " rad in one sample (" +
             format_value(Ts) + " s), faster than safety.max_rate " + format_value(limits.max_rate) + " rad/s";
    case FaultReason::sensor_stuck:
      return "y stayed at " + format_value(y) + " rad with the output saturated for safety.stuck_after " +
             format_value(limits.stuck_after) + " s";
    case FaultReason::runaway:
      return "y = " + format_value(y) + " rad moved away from the setpoint ever faster for safety.runaway_after " +
             format_value(limits.runaway_after) +
             " s under a saturated output: a reversed motor or sensor, a controller of the wrong sign or a load "
             "beyond the motor's torque";
    default: return "";
  }
}

/// The plant-sign fault: the estimate that confirmed it.
std::string describe_plant_sign(const Sample& s, int gain_sign) {
  double gain = 0.0, deviation = 0.0;
  for (int k = 0; k < s.order; ++k) {
    gain += s.theta[static_cast<std::size_t>(s.order + k)];
    deviation += s.theta_std[static_cast<std::size_t>(s.order + k)];
  }
  return "identification gives the DC gain B(1) = " + detail::format_value(gain) + " (deviation at most " +
         detail::format_value(deviation) + "), against supervisor.gain_sign " + std::to_string(gain_sign) +
         ": the PD and the design would push the motor the wrong way";
}

}  // namespace

double relative_parameter_error(const std::vector<double>& estimate, const std::vector<double>& truth, int order) {
  double worst = 0.0;
  for (int part = 0; part < 2; ++part) {
    double scale = 0.0;
    for (int k = 0; k < order; ++k) scale = std::max(scale, std::abs(truth[part * order + k]));
    for (int k = 0; k < order; ++k) {
      const int i = part * order + k;
      const double denominator = std::max(std::abs(truth[i]), 0.01 * scale);
      worst = std::max(worst, std::abs(estimate[i] - truth[i]) / denominator);
    }
  }
  return std::isfinite(worst) ? worst : INFINITY;
}

bool RunSummary::final_relative_error_below(double bound) const {
  return truth_known() && relative_parameter_error(final_estimates, true_parameters, order) < bound;
}

RunSummary run_experiment(const Experiment& ex, const std::function<void(const Sample&)>& on_sample,
                          const std::atomic<int>* stop_signal) {
  const double Ts = ex.settings.sample_time;
  AnyLoop loop(ex.settings);
  const std::unique_ptr<BatchPlant> plant = make_batch_plant(ex, stop_signal);
  const int order = ex.settings.estimator.order;
  const auto last_n = static_cast<std::int64_t>(std::llround(ex.duration / Ts));

  RunSummary summary;
  summary.name = ex.name;
  summary.order = order;
  std::vector<double> truth = truth_for_order(*plant, order);
  StepTracker steps(ex.settings.setpoint, Ts);
  StepTracker true_angle_steps(ex.settings.setpoint, Ts);
  bool reading_differed = false;  // from the true angle, at some sample

  std::optional<IdentificationEpisode> episode;
  MonitorVerdict last_fallback = MonitorVerdict::ok;
  // Last time the error was at or above each bound; -inf: never.
  constexpr double kNever = -INFINITY;
  double last_above_5 = kNever, last_above_2 = kNever;
  auto close_episode = [&](double t_end, double error) {
    if (!episode) return;
    episode->t_end = t_end;
    episode->final_relative_error = error;
    auto settle = [&](double last_above) -> std::optional<double> {
      if (last_above == kNever) return 0.0;
      if (last_above >= t_end) return std::nullopt;  // still above at the end
      return last_above + Ts - episode->t_start;
    };
    episode->within_5pct = settle(last_above_5);
    episode->within_2pct = settle(last_above_2);
    summary.identification.push_back(*episode);
    episode.reset();
  };

  std::size_t next_event = 0;
  std::vector<double> estimate(2 * order);
  double last_error = 0.0;
  Sample s;
  std::int64_t completed = 0;
  // The server's checks, sample for sample: a fault holds the output at 0 V, as serve does,
  // until an event clears it. The summary keeps the first fault.
  SafetyMonitor safety(Ts);
  std::optional<RunFault> plant_failure;  // what ended the run, if the plant did
  auto fault_at = [&](std::int64_t n, const char* reason, std::string detail) {
    return RunFault{static_cast<double>(n) * Ts, n, reason, std::move(detail)};
  };
  for (std::int64_t n = 0; n <= last_n; ++n) {
    if (stop_signal != nullptr) {
      if (const int signal_number = stop_signal->load(std::memory_order_relaxed); signal_number != 0) {
        summary.interrupted_by = signal_number;
        break;
      }
    }
    const double t = static_cast<double>(n) * Ts;
    bool plant_changed = false;
    const bool ident_before = loop.settings().identification;
    while (next_event < ex.events.size() && ex.events[next_event].t <= t + 1e-9 * Ts) {
      const ExperimentEvent& event = ex.events[next_event];
      const ParsedCommand& command = event.command;
      loop.apply(command.loop);
      if (command.plant) {
        plant->set_parameters(*command.plant);
        truth = truth_for_order(*plant, order);
        plant_changed = true;
      }
      if (event.clear_fault) safety.clear();
      ++next_event;
    }
    const bool ident_now = loop.settings().identification;
    if (episode && (!ident_now || plant_changed)) close_episode(t - Ts, last_error);
    if (ident_now && (!ident_before || plant_changed || !episode)) {
      episode = IdentificationEpisode{t, t, std::nullopt, std::nullopt, 0.0};
      last_above_5 = kNever;
      last_above_2 = kNever;
    }

    const Reading y = plant->measure();
    const std::optional<double> true_angle = plant->true_angle();
    const bool read_ok = y.status == IoStatus::ok && std::isfinite(y.value);
    const SafetyConfig& limits = loop.settings().safety;
    const double last_y = safety.last_y();
    const FaultReason entered = safety.check_reading(read_ok ? y.value : NAN, limits);
    if (!read_ok) {  // the plant cannot go on: the run ends here
      plant_failure = fault_at(n, "sensor_read", "");
      break;
    }
    if (entered != FaultReason::none && !summary.fault) {
      summary.fault = fault_at(n, to_string(entered), describe_safety_fault(entered, y.value, last_y, limits, Ts));
    }
    s = loop.step(y.value, safety.faulted());
    if (safety.check_output(s, limits)) {
      s.held = true;  // these checks run after the step: this sample goes out at 0 V too
      if (!summary.fault) {
        const FaultReason reason = safety.reason();
        std::string detail = describe_safety_fault(reason, y.value, last_y, limits, Ts);
        if (reason == FaultReason::plant_sign) detail = describe_plant_sign(s, loop.settings().supervisor.gain_sign);
        summary.fault = fault_at(n, to_string(reason), std::move(detail));
      }
    }
    if (safety.faulted()) s.u = 0.0;  // what the server writes in fault
    const IoStatus written = plant->advance(s.u);
    const std::optional<double> applied = plant->applied_voltage();
    s.u_applied = applied.value_or(s.u);
    loop.record_applied(s.u_applied, applied.has_value());

    if (episode && !truth.empty()) {
      for (int i = 0; i < 2 * order; ++i) estimate[i] = s.theta[i];
      last_error = relative_parameter_error(estimate, truth, order);
      if (!(last_error < 0.05)) last_above_5 = t;
      if (!(last_error < 0.02)) last_above_2 = t;
    }
    if (s.fallback != last_fallback) {
      if (last_fallback != MonitorVerdict::ok) summary.fallbacks.back().until = t;
      if (s.fallback != MonitorVerdict::ok) summary.fallbacks.push_back({t, to_string(s.fallback), std::nullopt, false});
      last_fallback = s.fallback;
    }
    if (s.reidentifying && !summary.fallbacks.empty()) summary.fallbacks.back().reidentified = true;
    if (s.converged && !summary.converged_at) summary.converged_at = t;
    if (s.active == ActiveController::adaptive && !summary.adaptive_at) summary.adaptive_at = t;
    summary.suggested_order = s.suggested_order != 0 ? std::optional<int>(s.suggested_order) : std::nullopt;
    ++summary.ident_samples[static_cast<std::size_t>(s.ident)];
    steps.observe(s);
    if (true_angle) {
      Sample motor = s;
      motor.y = *true_angle;
      true_angle_steps.observe(motor);
      reading_differed = reading_differed || *true_angle != y.value;
    }
    summary.max_abs_u = std::max(summary.max_abs_u, std::abs(s.u));
    summary.saturated_samples += s.saturated ? 1 : 0;
    summary.prbs_withheld_samples += s.prbs_withheld ? 1 : 0;
    summary.holding_samples += s.holding ? 1 : 0;
    summary.max_p_trace = std::max(summary.max_p_trace, s.p_trace);
    for (int i = 0; i < 2 * order; ++i) summary.max_abs_estimate = std::max(summary.max_abs_estimate, std::abs(s.theta[i]));
    if (on_sample) on_sample(s);
    completed = n + 1;
    if (written != IoStatus::ok) {
      plant_failure = fault_at(n, "actuator_write", "");
      break;
    }
  }
  const std::string plant_detail = plant->finish();
  if (plant_failure) {
    plant_failure->detail = plant_detail;
    if (!summary.fault) {
      summary.fault = plant_failure;
    } else {  // after a safety fault: that one is the first, and the end is said beside it
      summary.fault->detail += "; then a " + plant_failure->reason + " fault at sample " +
                               std::to_string(plant_failure->sample) + " ended the run: " + plant_detail;
    }
  }
  close_episode(static_cast<double>(std::max<std::int64_t>(completed - 1, 0)) * Ts, last_error);
  steps.finish();
  true_angle_steps.finish();

  summary.samples = completed;
  summary.final_estimates.assign(s.theta.begin(), s.theta.begin() + 2 * order);
  summary.final_estimates_std.assign(s.theta_std.begin(), s.theta_std.begin() + 2 * order);
  if (loop.settings().estimator.friction_model || s.friction != 0.0 || s.offset != 0.0) {
    summary.final_friction = std::array<double, 2>{s.friction, s.offset};
  }
  summary.true_parameters = truth;
  summary.steps = steps.steps();
  if (reading_differed) summary.true_angle_steps = true_angle_steps.steps();
  summary.final_p_trace = s.p_trace;
  summary.final_mode = to_string(s.active);
  return summary;
}

json to_json(const RunSummary& s) {
  auto optional = [](const std::optional<double>& v) { return v ? json(*v) : json(nullptr); };
  json ident = json::array();
  for (const auto& e : s.identification) {
    json episode = {{"t_start", e.t_start}, {"t_end", e.t_end}};
    if (s.truth_known()) {  // else there is nothing to measure the estimates against
      episode["within_5pct"] = optional(e.within_5pct);
      episode["within_2pct"] = optional(e.within_2pct);
      episode["final_relative_error"] = e.final_relative_error;
    }
    ident.push_back(episode);
  }
  json fallbacks = json::array();
  for (const auto& f : s.fallbacks) {
    fallbacks.push_back({{"t", f.t}, {"reason", f.reason}, {"until", optional(f.until)}, {"reidentified", f.reidentified}});
  }
  json steps = json::array();
  for (std::size_t i = 0; i < s.steps.size(); ++i) {
    const StepFigures& st = s.steps[i];
    json step = {{"t", st.t},
                 {"from", st.from},
                 {"to", st.to},
                 {"overshoot_pct", st.overshoot_pct},
                 {"settling_time", optional(st.settling_time)},
                 {"steady_state_error", st.steady_state_error}};
    if (i < s.true_angle_steps.size()) {
      const StepFigures& motor = s.true_angle_steps[i];
      step["true_angle"] = {{"overshoot_pct", motor.overshoot_pct},
                            {"settling_time", optional(motor.settling_time)},
                            {"steady_state_error", motor.steady_state_error}};
    }
    steps.push_back(step);
  }
  json ident_samples = json::object();
  for (std::size_t k = 0; k < s.ident_samples.size(); ++k) {
    ident_samples[to_string(static_cast<IdentState>(k))] = s.ident_samples[k];
  }
  const int N = s.order;
  auto named = [N](const std::vector<double>& theta) {
    json out = json::object();
    for (int k = 0; k < N; ++k) {
      std::string a = "a", b = "b";  // not "a" + to_string(): GCC 12 warns falsely (PR 105329)
      a += std::to_string(k + 1);
      b += std::to_string(k + 1);
      out[a] = std::isfinite(theta[k]) ? json(theta[k]) : json(nullptr);
      out[b] = std::isfinite(theta[N + k]) ? json(theta[N + k]) : json(nullptr);
    }
    return out;
  };
  json out = {{"name", s.name},
             {"samples", s.samples},
             {"order", s.order},
             {"final_estimates", named(s.final_estimates)},
             {"final_estimates_std", named(s.final_estimates_std)},
             {"true_parameters", s.truth_known() ? named(s.true_parameters) : json(nullptr)},
             {"final_relative_error", s.truth_known() ? json(relative_parameter_error(s.final_estimates, s.true_parameters, s.order))
                                                      : json(nullptr)},
             {"converged_at", optional(s.converged_at)},
             {"adaptive_at", optional(s.adaptive_at)},
             {"ident_samples", ident_samples},
             {"identification", ident},
             {"fallbacks", fallbacks},
             {"suggested_order", s.suggested_order ? json(*s.suggested_order) : json(nullptr)},
             {"steps", steps},
             {"max_abs_u", s.max_abs_u},
             {"saturated_samples", s.saturated_samples},
             {"prbs_withheld_samples", s.prbs_withheld_samples},
             {"holding_samples", s.holding_samples},
             {"final_friction", s.final_friction ? json{{"friction", (*s.final_friction)[0]}, {"offset", (*s.final_friction)[1]}}
                                                 : json(nullptr)},
             {"final_p_trace", s.final_p_trace},
             {"max_p_trace", s.max_p_trace},
             {"max_abs_estimate", s.max_abs_estimate},
             {"final_mode", s.final_mode}};
  if (s.interrupted_by != 0) {
    const char* name = sigabbrev_np(s.interrupted_by);
    out["interrupted"] = {{"signal", name != nullptr ? std::string("SIG") + name : std::to_string(s.interrupted_by)}};
  }
  if (s.fault) {
    out["fault"] = {{"t", s.fault->t}, {"sample", s.fault->sample}, {"reason", s.fault->reason}, {"detail", s.fault->detail}};
  }
  return out;
}

}  // namespace selftune
