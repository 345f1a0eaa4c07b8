#pragma once
// Everything a user can set on the loop, validated once at the boundary. A command is these
// settings with some fields changed plus one-shot actions; the loop applies them between samples.

#include <array>
#include <optional>
#include <string>

#include "core/erls.hpp"
#include "core/pd.hpp"
#include "core/pole_placement.hpp"
#include "core/prbs.hpp"
#include "core/validation.hpp"

namespace selftune {

inline constexpr int kMaxOrder = 3;
inline constexpr int kMaxParams = 2 * kMaxOrder;

/// Requested operating mode.
enum class Mode {
  off,       ///< 0 V, no PRBS
  pd,        ///< the fixed PD of eq 14
  adaptive,  ///< pole placement from the current estimates (PD until a design exists)
  automatic, ///< PD until identification has converged, then adaptive; PD again if the estimate turns invalid
};

/// The controller that produced the output of a sample.
enum class ActiveController { off, pd, adaptive };

/// How the ARX parameters are estimated (docs/algorithms.md section 3).
enum class EstimatorMethod {
  erls,  ///< exponentially weighted least squares, paper eq 7-11
  iv,    ///< recursive instrumental variables: no least-squares bias under sensor noise (section 3.1)
};

const char* to_string(Mode mode);
const char* to_string(ActiveController active);
const char* to_string(ControllerForm form);
const char* to_string(Forgetting forgetting);
const char* to_string(EstimatorMethod method);
std::optional<Mode> mode_from_string(const std::string& text);
std::optional<ControllerForm> form_from_string(const std::string& text);
std::optional<Forgetting> forgetting_from_string(const std::string& text);
std::optional<EstimatorMethod> method_from_string(const std::string& text);

struct EstimatorSettings {
  int order = 2;  ///< ARX order: 2 (eq 13) or 3 (eq 12); fixed once the loop runs
  EstimatorMethod method = EstimatorMethod::erls;
  /// lambda, delta, forgetting and the trace bound, for either method (iv: exponential only).
  ErlsConfig erls;
  /// Time constant of the iv method's prefilter 1 / (1 - c z^-1)^2, c = exp(-Ts / iv_prefilter),
  /// s; 0: none. It stands in for the refined IV's 1 / A(z) (section 3.1): 0.2 s is near the
  /// paper motor's mechanical time constant (0.23 s), whose pole A has.
  double iv_prefilter = 0.2;
  /// theta(0) = [a1 .. aN, b1 .. bN]; only the first 2N entries are used.
  std::array<double, kMaxParams> theta0{};
  /// Freeze the update when the input stops exciting the loop (docs/algorithms.md section 3).
  bool freeze_on_low_excitation = true;
  /// RMS of the regressor's input increment u(n-1) - u(n-2) below which excitation counts as
  /// lost, V. 0 (the default) means a third of the PRBS amplitude, at least 0.01 V: the PRBS
  /// itself gives about 1.4 times its amplitude, closed-loop sensor noise far less.
  double excitation_threshold = 0.0;
  /// Excitation counts only above this multiple of the noise floor: the measure's level while
  /// the PRBS is off and the loop regulates, where the controller turns sensor noise into input
  /// increments (0.4 V rms at 1 kHz under the adaptive law, which the threshold above passed for
  /// excitation). The threshold is the larger of the two. 0 turns it off (docs/algorithms.md 3).
  double excitation_over_noise = 2.0;
  /// Time constant of the excitation measure (an exponential average of the squared
  /// increment), samples. Short, because P grows by 1/lambda every sample it waits.
  int excitation_window = 5;
  /// Updates are frozen after this many consecutive samples of low excitation, so a run that
  /// starts from rest (the measure still zero) is not frozen before the PRBS reaches phi.
  int freeze_after = 5;
  /// Once frozen, updates resume only when the measure exceeds this multiple of the threshold:
  /// the hysteresis keeps sensor-noise bursts from unfreezing a loop at rest. >= 1.
  double resume_factor = 2.0;
  /// Freeze the update, too, while the output does not respond: a PRBS below the break-away
  /// voltage of a motor with static friction, a dead zone or a stalled motor move the input but
  /// not the output, and a model fitted to that is noise. Judged without a noise level, by how
  /// consecutive increments of the output agree, 2 dy(n) dy(n-1) / (dy(n)^2 + dy(n-1)^2),
  /// averaged: a moving output's increments are smooth (near +1: the sample time is below the
  /// mechanical time constant), white sensor noise gives increments correlated -1/2, whose
  /// average agreement is (1 - sqrt(1 - 1/4)) / (-1/2) = -0.27, and an output that does not
  /// change counts -1. Frozen below -0.15 (motion whose increments vary less than a third of
  /// the noise's: correlation -0.29), resumed above 0.2 (+3.5 standard deviations of the noise's
  /// average over 30 samples). Off by default for now: it stops all updates on a motor that
  /// does not move, but a PRBS moving a motor under PD with 10 mrad of noise also reads as
  /// weak agreement (the closed loop's increments change sign with the PRBS), and 7 % of such
  /// samples froze (tests/server/test_scenarios.cpp).
  bool freeze_on_no_response = false;
  /// Time constant of that average (exponential), samples.
  int response_window = 30;
  /// The friction-aware model (docs/algorithms.md section 9): one more regressor term, the sign
  /// of the measured speed, whose estimate is the Coulomb friction as volts of input. The pole
  /// placement uses the linear part [a, b] only. erls only.
  bool friction_model = false;
  /// With friction_model, a constant term too: the offset (a load torque, an amplifier's bias)
  /// as volts. Off by default: on a position plant held near one angle the constant is nearly
  /// collinear with A(1) y, and without a load the fit trades the integrator for an offset
  /// (measured on the lab-servo preset: a1 + a2 = -0.96 instead of -1, offsets of 0.2-0.6 V).
  bool offset_model = false;
  /// Below this measured speed, |y(n-1) - y(n-2)| / Ts, rad/s, the motor counts as at rest and
  /// the sign term is 0: at rest friction is static, not Coulomb, and the sign of sensor noise
  /// would only add noise to the regression.
  double motion_speed = 0.2;
};

struct PrbsSettings {
  bool enabled = false;
  PrbsConfig config;
  /// `"amplitude": "auto"`: start from config.amplitude and raise it by kAutoAmplitudeStep each
  /// window in which the output does not respond to the PRBS (docs/algorithms.md section 4), up
  /// to max_amplitude and the voltage limit; identification holds (ident no_response) until it
  /// does. A motor with static friction or a dead zone does not move below its break-away voltage.
  bool auto_amplitude = false;
  double max_amplitude = 3.0;  ///< V, the most "auto" may raise the amplitude to
  static constexpr double kAutoAmplitudeStep = 1.5;
  /// The output responds when the correlation of its increment dy(n) with the sign of the
  /// PRBS at n-1, over a window of two PRBS periods, reaches kRespondingCorrelation, and has
  /// stopped responding when it falls below kStalledCorrelation. Measured on the lab-servo
  /// preset under the PD (tests/server/test_scenarios.cpp): 0.46-0.53 while the PRBS moves the
  /// motor, -0.19 to 0.27 while it does not (white noise alone would give +-0.13, 1/sqrt(62)).
  static constexpr double kRespondingCorrelation = 0.35;
  static constexpr double kStalledCorrelation = 0.2;
};

/// When identification counts as converged (for mode auto and the status).
struct SupervisorConfig {
  /// Expected sign of the plant's DC gain B(1): +1 or -1. An estimate of the other sign is invalid.
  int gain_sign = 1;
  /// Window over which the estimate's change is measured, samples; 0 means one PRBS period.
  int converge_window = 0;
  /// Converged when, over two consecutive windows, the a- and b-parts of the estimate each
  /// changed by less than this fraction of their largest magnitude.
  /// 5 %: with lambda = 0.95 and 1 mrad of sensor noise the b estimates move by 2-5 % per window.
  double converge_tolerance = 0.05;
  /// Converged also requires every estimate's standard deviation (docs/algorithms.md section 3.2)
  /// below this fraction of the largest magnitude of its part (a or b). 0: not required.
  double converge_max_std = 0.0;
  /// A design is adopted only if it stabilizes every plant within this many standard
  /// deviations of the estimate (robustness_ratio below 1, docs/algorithms.md section 8.1), and
  /// a window counts towards convergence only then. 0: not checked.
  double robust_sigmas = 3.0;
  /// The performance monitor (docs/algorithms.md section 8): errors within this band, rad (at
  /// least 4 times the reading's noise), are neither overshoot nor oscillation. 0 turns the
  /// monitor off. A step that overshoots by more than the designed overshoot plus a quarter of
  /// the step, or an oscillation that does not die out, falls back to the PD.
  double oscillation_band = 0.02;
  /// In auto, after such a fall-back, identify again with the PRBS on (at the settings'
  /// amplitude) until converged, then hand back; false: stay on the PD until identification
  /// converges through the settings.
  bool reidentify = true;
  /// ... for at most this long, s (0: no limit): under noise that identification cannot see
  /// through it may never converge, and a PRBS shaking the rig for ever is worse than the PD.
  /// Then the PRBS stops and the PD stays until a mode is chosen or identification converges
  /// through the settings.
  double reidentify_timeout = 60.0;
};

/// Limits the server checks every sample; crossing one is a fault (0 V until cleared).
struct SafetyConfig {
  double position_min = -1e4;  ///< soft limit, rad: a reading below it is a fault
  double position_max = 1e4;   ///< soft limit, rad
  /// Largest believable speed, rad/s: a reading that jumps by more than max_rate Ts from the
  /// last one is a sensor fault (a noise burst, a glitch). 0 turns the check off.
  double max_rate = 0.0;
  /// A reading that does not change at all for this long while the output is saturated means
  /// a stuck sensor or a stalled motor: a fault. s; 0 turns the check off.
  double stuck_after = 0.0;
  /// The output at one limit (on most samples: noise dips it off) for this long at one setpoint
  /// while the error, of one sign, grew by more than kRunawayGrowth without slowing down, s: the motor accelerates away
  /// under full output (a reversed motor or sensor, a controller of the wrong sign, a load
  /// beyond the motor's torque), a fault. A motor braking from an overshoot slows down and is
  /// not one. 0 turns the check off.
  double runaway_after = 0.25;
  static constexpr double kRunawayGrowth = 0.05;  ///< rad
};

struct LoopSettings {
  double sample_time = 0.05;  ///< Ts, s, fixed once the loop runs
  double setpoint = 0.0;      ///< r, rad
  Mode mode = Mode::pd;
  bool identification = false;  ///< ERLS updates on or off
  double voltage_limit = 10.0;  ///< the controller's output saturation, V
  EstimatorSettings estimator;
  PrbsSettings prbs;
  PdConfig pd;
  PolePlacementConfig pole_placement;
  SupervisorConfig supervisor;
  SafetyConfig safety;

  /// Checks every field; the first error names its dotted path.
  [[nodiscard]] std::optional<ValidationError> validate() const;
};

/// A validated change for the loop, applied all at once between two samples.
struct LoopCommand {
  LoopSettings settings;
  bool reset_estimator = false;  ///< back to theta0 and P(0)
};

}  // namespace selftune
