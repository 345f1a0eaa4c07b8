#pragma once
// What one sample of the loop produces: the record the stream, the log and the state show.

#include <array>
#include <cmath>
#include <cstdint>

#include "core/settings.hpp"

namespace selftune {

/// Identification state of a sample.
enum class IdentState : std::uint8_t {
  off = 0,       ///< updates disabled
  updating = 1,  ///< an update was committed at this sample
  frozen = 2,    ///< enabled, but held: excitation lost
  rejected = 3,  ///< enabled, but the update was not finite and was dropped
  no_response = 4,  ///< enabled, but held: the output does not respond to the input above its noise
  saturated = 5,    ///< enabled, but held: the regressor holds an output at the voltage limit the actuator may not have applied
};

const char* to_string(IdentState state);

/// The supervisor's judgement of this sample's design (docs/algorithms.md section 8). Anything
/// but `ok` keeps the last good controller.
enum class DesignVerdict : std::uint8_t {
  ok = 0,
  not_finite,           ///< the estimate or the controller is not finite
  ill_conditioned,      ///< rcond below pole_placement.min_rcond: a pole-zero cancellation
  wrong_gain_sign,      ///< the estimate's B(1) has the sign opposite to supervisor.gain_sign
  unstable_controller,  ///< a root of F outside kMaxControllerPole: the controller itself diverges
  not_robust,  ///< some plant within supervisor.robust_sigmas deviations of the estimate is not stabilized
};

const char* to_string(DesignVerdict verdict);

/// The performance monitor's finding (docs/algorithms.md section 8): the running adaptive loop
/// no longer behaves like its design, so the model is wrong. Anything but `ok` falls back to the PD.
enum class MonitorVerdict : std::uint8_t {
  ok = 0,
  overshoot,    ///< a step overshot far beyond the designed overshoot
  oscillation,  ///< the error oscillates without dying out
  chatter,      ///< the output switches between its limits every few samples
  /// In auto, every design for a convergence window was refused for anything but its
  /// robustness while the adaptive law ran: the estimate says the plant changed. The PD took
  /// over, and auto identifies again as after the others.
  invalid_model,
};

const char* to_string(MonitorVerdict verdict);

/// One sample. Plain data (trivially copyable) so it can cross threads through a ring.
struct Sample {
  std::int64_t n = 0;  ///< sample index
  double t = 0.0;      ///< n Ts, s
  double r = 0.0;      ///< setpoint, rad
  double y = 0.0;      ///< measured angle, rad
  double u = 0.0;      ///< applied voltage (controller + PRBS, saturated), V
  double u_c = 0.0;    ///< controller output before PRBS and saturation, V
  double prbs = 0.0;   ///< PRBS part of u, V (0 when off)
  double e = 0.0;      ///< a-priori ERLS prediction error, rad (0 when identification is off)
  int order = 2;
  std::array<double, kMaxParams> theta{};  ///< [a1 .. aN, b1 .. bN]
  /// Standard deviation of each estimate (docs/algorithms.md section 3.2); NaN before the first
  /// update.
  std::array<double, kMaxParams> theta_std{};
  std::array<double, kMaxOrder + 1> beta{};
  std::array<double, kMaxOrder - 1> alpha{};
  double T = 0.0;  ///< reference gain of the 2dof form
  Mode mode = Mode::pd;
  ActiveController active = ActiveController::pd;
  IdentState ident = IdentState::off;
  bool converged = false;      ///< identification converged (supervisor criterion)
  bool estimate_valid = false; ///< finite, right gain sign, well-conditioned design
  DesignVerdict design = DesignVerdict::not_finite;  ///< why estimate_valid is false, or ok
  /// Identification confirms a DC gain of the sign opposite to supervisor.gain_sign: the PD
  /// and the design assume the other one (positive feedback). The safety path faults on it.
  bool plant_sign_contradicted = false;
  /// The model order identification suggests instead of this one (Supervisor::suggested_order), 0 none.
  int suggested_order = 0;
  /// This sample's design against the estimate's uncertainty: robustness_ratio for one standard
  /// deviation, so below 1 / supervisor.robust_sigmas every plant within that many deviations
  /// is stabilized. NaN when not evaluated (an ill-conditioned design, or fewer than
  /// Estimator::kSpreadUpdates updates since the estimator's reset).
  double robustness = std::nan("");
  /// What the actuator applied for u, as the driver reports it (Driver::applied_voltage), else
  /// what was written: the regressor's input. Set by the server after the write; u until then.
  double u_applied = 0.0;
  bool saturated = false;      ///< the output hit the voltage limit
  bool prbs_withheld = false;  ///< the PRBS was left out: with it the output would have passed the limit
  bool held = false;           ///< the output was held at 0 V (the server's fault state)
  bool commissioning = false;  ///< the output came from the commissioning check, not a controller
  double p_trace = 0.0;        ///< trace of the ERLS covariance
  double excitation = 0.0;     ///< RMS of the regressor's input increment (iv: its instrument's), V
  /// Why the supervisor fell back from the adaptive controller and has not handed back yet
  /// (ok: it has not); `reidentifying` while auto identifies again on its own because of it.
  MonitorVerdict fallback = MonitorVerdict::ok;
  bool reidentifying = false;
  /// The fall-back is final (Supervisor::fallback_final): the PD stays until a mode is chosen.
  bool fallback_final = false;
  double excitation_floor = 0.0;  ///< its noise floor with the PRBS off (estimator.excitation_over_noise), V
  /// How consecutive increments of the output agree, averaged (EstimatorSettings): about +1
  /// while the output moves, -0.27 when it carries white sensor noise only, -1 when it does not
  /// change at all.
  double response = 0.0;
  double rcond = 0.0;          ///< conditioning of the latest design
  double prbs_amplitude = 0.0; ///< the PRBS amplitude in use, V (raised by "amplitude": "auto")
  /// Correlation of the output's increment with the PRBS's sign one sample before, over the
  /// last full window of two PRBS periods (PrbsSettings::auto_amplitude); 0 before one.
  double prbs_correlation = 0.0;
  /// The friction-aware model's estimates as volts of input (docs/algorithms.md section 9):
  /// Coulomb friction and offset; 0 without estimator.friction_model.
  double friction = 0.0;
  double offset = 0.0;
  /// The friction compensation added to u (pole_placement.friction_compensation), V.
  double u_friction = 0.0;
  bool holding = false;  ///< the hold near the setpoint holds the output (pole_placement.hold_band)
};

}  // namespace selftune
