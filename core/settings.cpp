#include "core/settings.hpp"

#include <utility>

#include "core/sample.hpp"

namespace selftune {

const char* to_string(Mode mode) {
  switch (mode) {
    case Mode::off: return "off";
    case Mode::pd: return "pd";
    case Mode::adaptive: return "adaptive";
    case Mode::automatic: return "auto";
  }
  return "?";
}

const char* to_string(ActiveController active) {
  switch (active) {
    case ActiveController::off: return "off";
    case ActiveController::pd: return "pd";
    case ActiveController::adaptive: return "adaptive";
  }
  return "?";
}

const char* to_string(ControllerForm form) {
  return form == ControllerForm::paper ? "paper" : "2dof";
}

const char* to_string(Forgetting forgetting) {
  return forgetting == Forgetting::exponential ? "exponential" : "directional";
}

const char* to_string(EstimatorMethod method) { return method == EstimatorMethod::erls ? "erls" : "iv"; }

const char* to_string(IdentState state) {
  switch (state) {
    case IdentState::off: return "off";
    case IdentState::updating: return "updating";
    case IdentState::frozen: return "frozen";
    case IdentState::rejected: return "rejected";
    case IdentState::no_response: return "no_response";
    case IdentState::saturated: return "saturated";
  }
  return "?";
}

const char* to_string(DesignVerdict verdict) {
  switch (verdict) {
    case DesignVerdict::ok: return "ok";
    case DesignVerdict::not_finite: return "not_finite";
    case DesignVerdict::ill_conditioned: return "ill_conditioned";
    case DesignVerdict::wrong_gain_sign: return "wrong_gain_sign";
    case DesignVerdict::unstable_controller: return "unstable_controller";
    case DesignVerdict::not_robust: return "not_robust";
  }
  return "?";
}

const char* to_string(MonitorVerdict verdict) {
  switch (verdict) {
    case MonitorVerdict::ok: return "ok";
    case MonitorVerdict::overshoot: return "overshoot";
    case MonitorVerdict::oscillation: return "oscillation";
    case MonitorVerdict::chatter: return "chatter";
    case MonitorVerdict::invalid_model: return "invalid_model";
  }
  return "?";
}

std::optional<Mode> mode_from_string(const std::string& text) {
  for (Mode m : {Mode::off, Mode::pd, Mode::adaptive, Mode::automatic}) {
    if (text == to_string(m)) return m;
  }
  return std::nullopt;
}

std::optional<ControllerForm> form_from_string(const std::string& text) {
  if (text == "paper") return ControllerForm::paper;
  if (text == "2dof") return ControllerForm::two_dof;
  return std::nullopt;
}

std::optional<Forgetting> forgetting_from_string(const std::string& text) {
  if (text == "exponential") return Forgetting::exponential;
  if (text == "directional") return Forgetting::directional;
  return std::nullopt;
}

std::optional<EstimatorMethod> method_from_string(const std::string& text) {
  if (text == "erls") return EstimatorMethod::erls;
  if (text == "iv") return EstimatorMethod::iv;
  return std::nullopt;
}

namespace {

std::optional<ValidationError> check_int(const std::string& field, int v, int lo, int hi) {
  if (v >= lo && v <= hi) return std::nullopt;
  return ValidationError{field, field + " " + std::to_string(v) + " must be in [" + std::to_string(lo) + ", " +
                                    std::to_string(hi) + "]"};
}

}  // namespace

std::optional<ValidationError> LoopSettings::validate() const {
  using detail::check_range;
  if (auto e = check_range("sample_time", sample_time, 1e-4, 10.0, true, true)) return e;
  if (auto e = check_range("setpoint", setpoint, -1e4, 1e4, true, true)) return e;
  if (auto e = check_range("voltage_limit", voltage_limit, 0.0, 1e3, false, true)) return e;

  if (estimator.order != 2 && estimator.order != 3) {
    return ValidationError{"estimator.order", "estimator.order " + std::to_string(estimator.order) + " must be 2 or 3"};
  }
  if (auto e = estimator.erls.validate("estimator.")) return e;
  if (estimator.method == EstimatorMethod::iv && estimator.erls.forgetting != Forgetting::exponential) {
    return ValidationError{"estimator.method", "estimator.method \"iv\" needs estimator.forgetting \"exponential\""};
  }
  if (auto e = check_range("estimator.iv_prefilter", estimator.iv_prefilter, 0.0, 1e3, true, true)) return e;
  for (int i = 0; i < kMaxParams; ++i) {
    if (auto e = detail::check_range("estimator.theta0[" + std::to_string(i) + "]", estimator.theta0[i], -1e6, 1e6,
                                     true, true)) {
      return e;
    }
  }
  if (auto e = check_range("estimator.excitation_threshold", estimator.excitation_threshold, 0.0, 1e3, true, true)) {
    return e;
  }
  if (auto e = check_int("estimator.excitation_window", estimator.excitation_window, 1, 100000)) return e;
  if (auto e = check_int("estimator.freeze_after", estimator.freeze_after, 1, 1000000)) return e;
  if (auto e = check_range("estimator.resume_factor", estimator.resume_factor, 1.0, 1e3, true, true)) return e;
  if (auto e = check_int("estimator.response_window", estimator.response_window, 1, 1000000)) return e;
  if (auto e = check_range("estimator.excitation_over_noise", estimator.excitation_over_noise, 0.0, 100.0, true, true)) {
    return e;
  }
  if (auto e = check_range("estimator.motion_speed", estimator.motion_speed, 0.0, 1e4, true, true)) return e;
  if (estimator.offset_model && !estimator.friction_model) {
    return ValidationError{"estimator.offset_model", "estimator.offset_model needs estimator.friction_model"};
  }
  if (estimator.friction_model && estimator.method != EstimatorMethod::erls) {
    return ValidationError{"estimator.friction_model", "estimator.friction_model needs estimator.method \"erls\""};
  }

  if (auto e = prbs.config.validate("prbs.")) return e;
  if (auto e = detail::check_range("prbs.max_amplitude", prbs.max_amplitude, 0.0, 1e3, false, true)) return e;
  if (auto e = pd.validate("pd.")) return e;
  if (auto e = pole_placement.validate(sample_time, "pole_placement.")) return e;
  if (pole_placement.friction_compensation && !estimator.friction_model) {
    return ValidationError{"pole_placement.friction_compensation",
                           "pole_placement.friction_compensation needs estimator.friction_model: it compensates "
                           "the model's friction estimate"};
  }

  if (supervisor.gain_sign != 1 && supervisor.gain_sign != -1) {
    return ValidationError{"supervisor.gain_sign",
                           "supervisor.gain_sign " + std::to_string(supervisor.gain_sign) + " must be 1 or -1"};
  }
  // A PD whose sign contradicts the plant's is positive feedback: refused rather than run.
  for (const auto& [name, gain] : {std::pair{"pd.kp", pd.kp}, std::pair{"pd.kd", pd.kd}}) {
    if (gain * supervisor.gain_sign < 0.0) {
      return ValidationError{name, std::string(name) + " " + detail::format_value(gain) +
                                       " has the sign opposite to supervisor.gain_sign " +
                                       std::to_string(supervisor.gain_sign) +
                                       ": that PD would push the motor away from the setpoint"};
    }
  }
  if (auto e = check_int("supervisor.converge_window", supervisor.converge_window, 0, 1000000)) return e;
  if (auto e = check_range("supervisor.converge_tolerance", supervisor.converge_tolerance, 0.0, 1.0, false, true)) {
    return e;
  }
  if (auto e = check_range("supervisor.oscillation_band", supervisor.oscillation_band, 0.0, 1e3, true, true)) return e;
  if (auto e = check_range("supervisor.reidentify_timeout", supervisor.reidentify_timeout, 0.0, 1e6, true, true)) {
    return e;
  }
  if (auto e = check_range("supervisor.converge_max_std", supervisor.converge_max_std, 0.0, 1e3, true, true)) return e;
  if (auto e = check_range("supervisor.robust_sigmas", supervisor.robust_sigmas, 0.0, 10.0, true, true)) return e;
  if (auto e = check_range("safety.position_min", safety.position_min, -1e4, 1e4, true, true)) return e;
  if (auto e = check_range("safety.position_max", safety.position_max, -1e4, 1e4, true, true)) return e;
  if (!(safety.position_min < safety.position_max)) {
    return ValidationError{"safety.position_max", "safety.position_max " + detail::format_value(safety.position_max) +
                                                      " must be above safety.position_min " +
                                                      detail::format_value(safety.position_min)};
  }
  if (setpoint < safety.position_min || setpoint > safety.position_max) {
    return ValidationError{"setpoint", "setpoint " + detail::format_value(setpoint) + " is outside the soft limits [" +
                                           detail::format_value(safety.position_min) + ", " +
                                           detail::format_value(safety.position_max) + "]"};
  }
  if (auto e = check_range("safety.max_rate", safety.max_rate, 0.0, 1e7, true, true)) return e;
  if (auto e = check_range("safety.stuck_after", safety.stuck_after, 0.0, 3600.0, true, true)) return e;
  if (auto e = check_range("safety.runaway_after", safety.runaway_after, 0.0, 3600.0, true, true)) return e;
  return std::nullopt;
}

}  // namespace selftune
