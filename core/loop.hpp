#pragma once
// SelfTuningLoop: one sample of the whole algorithm (docs/algorithms.md section 2): ERLS update,
// supervisor (core/supervisor.hpp: the validity of each design, the last good controller, the
// convergence tracker, the mode switch), PD or pole-placement control law, PRBS, saturation with
// anti-windup.

#include <Eigen/Core>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <variant>

#include "core/estimator.hpp"
#include "core/pd.hpp"
#include "core/pole_placement.hpp"
#include "core/prbs.hpp"
#include "core/response_monitor.hpp"
#include "core/robustness.hpp"
#include "core/sample.hpp"
#include "core/settings.hpp"
#include "core/supervisor.hpp"

namespace selftune {

/// The ARX regressor of eq 4 for order N: phi(n) = [-y(n-1) .. -y(n-N), u(n-1) .. u(n-N)],
/// theta = [a1 .. aN, b1 .. bN]. `y_past[k]` and `u_past[k]` hold y(n-1-k) and u(n-1-k).
template <int N>
Eigen::Matrix<double, 2 * N, 1> arx_regressor(const std::array<double, N>& y_past, const std::array<double, N>& u_past) {
  Eigen::Matrix<double, 2 * N, 1> phi;
  for (int k = 0; k < N; ++k) {
    phi(k) = -y_past[k];
    phi(N + k) = u_past[k];
  }
  return phi;
}

/// The self-tuning position controller for an ARX model of order N (2 or 3).
/// Construct with validated settings; step() is real-time safe: no allocation, no I/O.
template <int N>
class SelfTuningLoop {
 public:
  static constexpr int kOrder = N;
  static constexpr int kParams = 2 * N;
  using Vector = Eigen::Matrix<double, kParams, 1>;
  /// Updates before the estimate's uncertainty judges a design (design_robustness).
  static constexpr int kSpreadUpdates = 5 * kParams;
  /// Updates between evaluations of a design's robustness, and the move of the estimate that
  /// asks for one sooner (design_robustness).
  static constexpr int kRobustnessEvery = 8;
  static constexpr double kRobustnessMove = 1e-2;

  /// `settings` must have passed validate() and have estimator.order == N.
  explicit SelfTuningLoop(const LoopSettings& settings) : settings_(settings), monitor_(settings.sample_time) {
    r_past_.fill(settings.setpoint);  // a setpoint held since before the start: no step at n = 0
    erls_.configure(settings, theta0());
    prbs_.configure(settings.prbs.config);
    pd_.set_config(settings.pd);
    robustness_grid_ = RobustnessGrid(settings.pole_placement.zeta, settings.pole_placement.wn, settings.sample_time);
    if (settings.prbs.auto_amplitude) {
      auto_amplitude_ = std::min({settings.prbs.config.amplitude, settings.prbs.max_amplitude, settings.voltage_limit});
      prbs_.set_amplitude(auto_amplitude_);
    }
  }

  /// Applies a validated command between samples: all of it or, if it tries to change the
  /// order or the sample time, none (returns false). Real-time safe.
  bool apply(const LoopCommand& command) {
    const LoopSettings& next = command.settings;
    if (next.estimator.order != N || next.sample_time != settings_.sample_time) return false;
    const LoopSettings previous = settings_;
    settings_ = next;

    const PrbsConfig& p0 = previous.prbs.config;
    const PrbsConfig& p1 = next.prbs.config;
    if (p0.bits != p1.bits || p0.seed != p1.seed || p0.divider != p1.divider) {
      prbs_.configure(p1);
    } else if (p0.amplitude != p1.amplitude) {
      prbs_.set_amplitude(p1.amplitude);  // keeps the sequence going
    }
    // Each identification run starts the sequence from its seed, so runs are reproducible.
    if (next.prbs.enabled && !previous.prbs.enabled) prbs_.restart();

    if (next.prbs.auto_amplitude && !previous.prbs.auto_amplitude) {
      auto_amplitude_ = next.prbs.config.amplitude;
      prbs_responding_ = false;
    }
    if (!next.prbs.auto_amplitude && previous.prbs.auto_amplitude) prbs_.set_amplitude(p1.amplitude);
    if (next.prbs.enabled && !previous.prbs.enabled) reset_response_window();
    if (!next.prbs.enabled) prbs_response_measured_ = false;  // no PRBS, no measured response
    if (next.prbs.auto_amplitude) {
      auto_amplitude_ = std::min({auto_amplitude_, next.prbs.max_amplitude, next.voltage_limit});
      prbs_.set_amplitude(auto_amplitude_);
    }

    erls_.retune(next, theta0());
    pd_.set_config(next.pd);
    robustness_known_ = false;  // the design or the estimator's settings may have changed
    if (next.pole_placement.zeta != previous.pole_placement.zeta || next.pole_placement.wn != previous.pole_placement.wn) {
      robustness_grid_ = RobustnessGrid(next.pole_placement.zeta, next.pole_placement.wn, next.sample_time);
    }
    if (next.identification && !previous.identification) {
      low_excitation_count_ = 0;
      supervisor_.restart_identification();
    }
    if (next.mode != previous.mode) supervisor_.clear_fallback();
    if (command.reset_estimator) reset_estimator();
    return true;
  }

  /// One sample: takes the measured angle y(n) (rad), returns the record whose `u` is the
  /// voltage to hold until the next sample. `hold_off` forces 0 V and no identification for
  /// this sample whatever the mode (the server's fault state), keeping the histories current
  /// so the controller resumes without a kick. Real-time safe.
  Sample step(double y, bool hold_off = false) {
    Sample s;
    s.n = n_;
    s.t = static_cast<double>(n_) * settings_.sample_time;
    s.r = settings_.setpoint;
    s.y = y;
    s.mode = settings_.mode;
    s.order = N;
    s.held = hold_off;
    const bool y_ok = std::isfinite(y);
    follow_reidentification();
    const bool identify = (settings_.identification || supervisor_.reidentifying()) && y_ok && !hold_off;

    track_prbs_response(y, prbs_past_);
    identify_sample(y, identify, s);

    // Redesign from the current estimate every sample; keep the last good controller.
    std::array<double, N> a, b;
    for (int k = 0; k < N; ++k) {
      a[k] = erls_.theta()(k);
      b[k] = erls_.theta()(N + k);
    }
    const auto d = desired_polynomial(settings_.pole_placement.zeta, settings_.pole_placement.wn,
                                      settings_.sample_time);
    const DesignResult<N> design =
        design_pole_placement<N>(a, b, d, settings_.pole_placement.min_rcond, settings_.pole_placement.observer_pole);
    s.robustness = design_robustness(design, !identify || supervisor_.converged());
    s.design = supervisor_.observe_design(design, erls_.theta(), settings_.supervisor, identify, s.robustness);
    s.estimate_valid = s.design == DesignVerdict::ok;
    s.plant_sign_contradicted = supervisor_.plant_sign_contradicted();
    s.suggested_order = supervisor_.suggested_order();
    s.rcond = design.rcond;
    s.converged = supervisor_.converged();

    // Supervisor: the controller for this sample, bumpless hand-overs to the PD.
    const ActiveController before = supervisor_.active();
    const ActiveController active = supervisor_.choose(settings_.mode, hold_off, pd_, u_c_past_[0], err_past_[0]);
    // Auto left a running adaptive loop because the estimate refused every design for a
    // window: the model is wrong, as when the monitor finds it so; auto identifies again.
    if (settings_.mode == Mode::automatic && !hold_off && before == ActiveController::adaptive &&
        active == ActiveController::pd && supervisor_.model_invalid()) {
      supervisor_.model_mismatch(MonitorVerdict::invalid_model, settings_.mode, settings_.supervisor);
    }
    s.active = active;

    // Control law on the error (eq 14 or eq 15) or in the two-degree-of-freedom form.
    const double err = y_ok ? s.r - y : 0.0;
    update_hold(err, y, y_ok, active);
    double u_c = 0.0;
    double u_friction = 0.0;
    if (y_ok && active == ActiveController::pd) {
      u_c = pd_.step(err, err_past_[0]);
    } else if (holding_) {
      u_c = hold_law(y);  // the law without its integral action: nothing integrates against static friction
      u_friction = held_u_friction_;
    } else if (y_ok && active == ActiveController::adaptive) {
      u_c = pole_placement_law(err, y);
      u_friction = friction_compensation();
    }
    held_u_friction_ = u_friction;
    const double limit = settings_.voltage_limit;
    const double drawn = (prbs_enabled() && active != ActiveController::off) ? prbs_.next() : 0.0;
    // Where the control and the PRBS together would pass the limit, the PRBS is withheld: the
    // limit would cut its one side only, which takes the PRBS's half amplitude off the control's
    // average (a load held near the limit was lost) and excites next to nothing.
    const double control = u_c + u_friction;
    s.prbs_withheld = drawn != 0.0 && std::abs(control) + std::abs(drawn) > limit;
    const double prbs = s.prbs_withheld ? 0.0 : drawn;
    double u = control + prbs;
    if (!std::isfinite(u)) u = 0.0;  // never let a NaN reach the motor
    s.saturated = std::abs(u) > limit;
    supervisor_.observe_output(s.saturated);
    u = std::clamp(u, -limit, limit);
    // Anti-windup: the controller's recursion continues from what it could actually apply.
    const double u_c_held = std::isfinite(u_c) ? std::clamp(u_c, -limit, limit) : 0.0;
    s.u_c = u_c;
    s.u = u;
    s.u_applied = u;
    s.prbs = prbs;
    s.u_friction = u_friction;
    s.holding = holding_;
    // Does the adaptive loop still behave like its design? If not, the PD from the next sample.
    // While the PRBS moves the motor there is no step response to judge, only the control's chatter.
    const double control_applied = std::isfinite(control) ? std::clamp(control, -limit, limit) : 0.0;
    const bool adaptive = active == ActiveController::adaptive;
    if (adaptive && n_ > 0 && s.r != r_past_[0] && monitor_.judges_next_step()) {
      designed_step_ = designed_step_overshoot<N>(a, b, supervisor_.controller(), settings_.pole_placement.form,
                                                  overshoot_samples());
    }
    const MonitorVerdict found =
        monitor_.check(s.r, y, u, s.saturated, adaptive, prbs_enabled(), settings_.pole_placement.zeta,
                       settings_.pole_placement.wn, settings_.supervisor.oscillation_band, control_applied,
                       std::abs(control) >= limit, designed_step_);
    supervisor_.model_mismatch(found, settings_.mode, settings_.supervisor);
    if (monitor_.answered_step()) supervisor_.model_proven();
    s.fallback = supervisor_.fallback();
    s.reidentifying = supervisor_.reidentifying();
    s.fallback_final = supervisor_.fallback_final();
    prbs_past_ = prbs;

    shift(y_past_, y_ok ? y : y_past_[0]);
    shift(u_past_, u);
    shift(input_known_, std::abs(u) < limit);  // at the limit: unknown until record_applied()
    shift(u_c_past_, u_c_held);
    shift(err_past_, err);
    shift(r_past_, s.r);
    erls_.record_input(s.r, prbs);

    for (int k = 0; k < kParams; ++k) s.theta[k] = erls_.theta()(k);
    if (s.ident != IdentState::updating) copy_theta_std(s);
    const ControllerCoefficients<N>& controller = supervisor_.controller();
    for (int k = 0; k <= N; ++k) s.beta[k] = controller.beta[k];
    for (int k = 0; k < N - 1; ++k) s.alpha[k] = controller.alpha[k];
    s.T = controller.T;
    s.p_trace = erls_.covariance_trace();
    s.prbs_amplitude = prbs_.config().amplitude;
    s.prbs_correlation = prbs_correlation_;
    copy_friction(s);
    ++n_;
    return s;
  }

  /// What went to the actuator for the last step()'s u, the regressor's u(n-1) from now on:
  /// `measured`, the voltage the driver knows it applied (Driver::applied_voltage), even at the
  /// loop's limit; else the voltage written, when the server wrote another than step()'s (0 V in
  /// a fault, the commissioning check's), known only below the limit. A sample whose input is
  /// not known is left out of the updates while it is in the regressor: an amplifier that
  /// saturates below the loop's limit makes the command wrong there. Call after step(), before
  /// the next. Real-time safe.
  void record_applied(double volts, bool measured = true) {
    if (!std::isfinite(volts)) return;
    u_past_[0] = volts;
    input_known_[0] = measured || std::abs(volts) < settings_.voltage_limit;
  }

  /// Back to theta0 and P(0); identification has to converge again.
  void reset_estimator() {
    robustness_known_ = false;
    erls_.reset();
    supervisor_.reset(erls_.theta());
  }

  /// Replays one recorded sample (`selftune replay`): identification from the measured y(n)
  /// exactly as step() does it, then the recorded applied voltage u(n) into the histories in
  /// place of a computed one. `identify` is whether the recording identified at this sample; a
  /// start of identification restarts the excitation count, as switching it on does live.
  /// `r` and `prbs` are the recorded setpoint and PRBS part of u(n): they drive the iv method's
  /// instrument and "amplitude": "auto"'s response test. `held_saturated`: the recording held this
  /// sample's update for an input at the limit its driver could not confirm (ident saturated);
  /// the log's u is taken as applied everywhere else. Real-time safe, though it is meant for logs.
  Sample replay(double y, double u, bool identify, double r = 0.0, double prbs = 0.0, bool held_saturated = false) {
    Sample s;
    s.n = n_;
    s.t = static_cast<double>(n_) * settings_.sample_time;
    s.y = y;
    s.u = u;
    s.u_applied = u;
    s.mode = settings_.mode;
    s.order = N;
    const bool y_ok = std::isfinite(y);
    if (identify && !replay_identifying_) low_excitation_count_ = 0;
    replay_identifying_ = identify;
    track_prbs_response(y, prbs_past_);
    if (held_saturated) input_known_[0] = false;
    identify_sample(y, identify && y_ok, s);
    input_known_[0] = true;
    prbs_past_ = std::isfinite(prbs) ? prbs : 0.0;
    shift(y_past_, y_ok ? y : y_past_[0]);
    shift(u_past_, std::isfinite(u) ? u : 0.0);
    shift(input_known_, true);  // the log's u is what was applied
    erls_.record_input(r, prbs);
    for (int k = 0; k < kParams; ++k) s.theta[k] = erls_.theta()(k);
    if (s.ident != IdentState::updating) copy_theta_std(s);
    s.p_trace = erls_.covariance_trace();
    s.prbs_amplitude = prbs_.config().amplitude;
    s.prbs_correlation = prbs_correlation_;
    copy_friction(s);
    s.converged = supervisor_.converged();
    ++n_;
    return s;
  }

  [[nodiscard]] const LoopSettings& settings() const { return settings_; }
  [[nodiscard]] const Estimator<N>& estimator() const { return erls_; }
  [[nodiscard]] const ControllerCoefficients<N>& controller() const { return supervisor_.controller(); }
  [[nodiscard]] bool has_controller() const { return supervisor_.has_controller(); }
  [[nodiscard]] bool converged() const { return supervisor_.converged(); }
  [[nodiscard]] const Supervisor<N>& supervisor() const { return supervisor_; }
  [[nodiscard]] std::int64_t sample_index() const { return n_; }

 private:
  Vector theta0() const {
    Vector v;
    for (int k = 0; k < kParams; ++k) v(k) = settings_.estimator.theta0[k];
    return v;
  }

  void copy_friction(Sample& s) const {
    const auto [friction, offset] = erls_.friction_volts();
    s.friction = friction;
    s.offset = offset;
  }

  /// The hold near the setpoint (PolePlacementConfig::hold_band, docs/algorithms.md section 9),
  /// decided before the control law from the error filtered over kErrorFilterTime.
  void update_hold(double err, double y, bool y_ok, ActiveController active) {
    const PolePlacementConfig& pp = settings_.pole_placement;
    if (y_ok) {
      filtered_error_ += error_filter_gain() * (err - filtered_error_);
      const double speed = (y - y_past_[0]) / settings_.sample_time;
      const double a = std::min(1.0, settings_.sample_time / PolePlacementConfig::kHoldTime);
      filtered_speed_ += a * (speed - filtered_speed_);
    }
    const bool same_setpoint = settings_.setpoint == hold_setpoint_;
    const bool allowed = pp.hold_band > 0.0 && y_ok && active == ActiveController::adaptive &&
                         !prbs_enabled() && same_setpoint;
    hold_setpoint_ = settings_.setpoint;
    if (!allowed) {
      holding_ = false;
      in_band_samples_ = 0;
      return;
    }
    const double magnitude = std::abs(filtered_error_);
    if (holding_) {
      // The motor moved under the hold (a load beyond static friction, or no friction to hold
      // it): the integral action resumes.
      const bool moved = std::abs(filtered_error_ - hold_start_error_) > 0.5 * pp.hold_band;
      holding_ = magnitude <= 2.0 * pp.hold_band && !moved;
      in_band_samples_ = 0;
      return;
    }
    in_band_samples_ = magnitude < pp.hold_band ? in_band_samples_ + 1 : 0;
    // Only a motor at rest is held: the hold keeps the law's action about the angle where it
    // began, and a motor still moving then (crossing the backlash, or without friction to stop
    // it) would be held where it came to rest instead.
    const bool at_rest = std::abs(filtered_speed_) * PolePlacementConfig::kHoldTime <
                         std::min(pp.hold_band, PolePlacementConfig::kRestTravel);
    holding_ = in_band_samples_ * settings_.sample_time >= PolePlacementConfig::kHoldTime && at_rest;
    if (holding_) hold_start_error_ = filtered_error_;
  }

  /// The gain of the error's first-order filter over kErrorFilterTime.
  [[nodiscard]] double error_filter_gain() const {
    return std::min(1.0, settings_.sample_time / PolePlacementConfig::kErrorFilterTime);
  }

  /// f sat(e_f / hold_band) - u0 from the friction model's estimates, each bounded by half the
  /// voltage limit so that a wild estimate cannot command the full output.
  double friction_compensation() const {
    const PolePlacementConfig& pp = settings_.pole_placement;
    if (!pp.friction_compensation) return 0.0;
    const auto [friction, offset] = erls_.friction_volts();
    const double bound = 0.5 * settings_.voltage_limit;
    const double f = std::clamp(friction, 0.0, bound);
    const double u0 = std::clamp(offset, -bound, bound);
    return f * std::clamp(filtered_error_ / pp.hold_band, -1.0, 1.0) - u0;
  }

  /// The noise floor of the excitation measure (section 3): block means of du^2 over blocks of
  /// max(20 samples, 0.5 s) while the PRBS is off, the floor the least of the last
  /// kNoiseFloorBlocks; until one is complete, the partial block's mean or the excitation
  /// measure when it started, whichever is larger (just after the PRBS stops, nothing to learn). Regulation at rest
  /// between steps gives the low blocks; a step's transient does not raise the floor unless it
  /// lasts the whole history. Starts again when the PRBS is switched off or the active
  /// controller changes, the two things that change what noise does to u.
  void track_noise_floor(double du) {
    const bool prbs_on = prbs_enabled();
    const ActiveController active = supervisor_.active();
    if (prbs_on != floor_prbs_on_ || active != floor_active_) {
      floor_prbs_on_ = prbs_on;
      floor_active_ = active;
      if (!prbs_on) {
        floor_blocks_ = floor_block_samples_ = 0;
        floor_block_sum_ = 0.0;
        floor_start_ms_ = excitation_ms_;
      }
    }
    if (prbs_on || !std::isfinite(du)) return;
    floor_block_sum_ += du * du;
    const auto length = std::max<std::int64_t>(20, std::llround(0.5 / settings_.sample_time));
    if (++floor_block_samples_ < length) return;
    floor_block_means_[static_cast<std::size_t>(floor_blocks_ % kNoiseFloorBlocks)] =
        floor_block_sum_ / static_cast<double>(length);
    ++floor_blocks_;
    floor_block_samples_ = 0;
    floor_block_sum_ = 0.0;
  }

  [[nodiscard]] double noise_floor_ms() const {
    if (floor_blocks_ == 0) {  // no block yet: the partial one, at least the level when it started
      const double partial = floor_block_samples_ > 0 ? floor_block_sum_ / static_cast<double>(floor_block_samples_) : 0.0;
      return std::max(partial, floor_start_ms_);
    }
    const auto blocks = std::min<std::int64_t>(floor_blocks_, kNoiseFloorBlocks);
    double least = floor_block_means_[0];
    for (std::int64_t k = 1; k < blocks; ++k) least = std::min(least, floor_block_means_[static_cast<std::size_t>(k)]);
    return least;
  }

  /// robustness_ratio of a well-conditioned design for one deviation of the estimate, NaN before
  /// kSpreadUpdates updates: a residual variance from a handful of residuals is no measure (the
  /// first update's, divided by its huge phi' P phi, rates any estimate precise). Evaluated
  /// again after kRobustnessEvery updates, when an estimate has moved by more than
  /// kRobustnessMove of its part's scale since, or after a change of settings; else the last
  /// value stands. A converging estimate moves little in a few updates, and each evaluation
  /// costs about a microsecond (a sample without it, a fifth of that); one that a plant change
  /// sets moving is judged every update (an adversarial session: a load kicked the estimate and
  /// the designs of the next 0.4 s, judged by the value from before, were adopted and chattered).
  /// Only where a design can be adopted (`adoptable`: identification off, or converged): an
  /// estimate on its way is adopted by nothing, and judging it every update made the step of a
  /// loop that identifies all the time five times dearer (bench full_step_order2).
  double design_robustness(const DesignResult<N>& design, bool adoptable) {
    const int updates = erls_.spread_updates();
    if (!design.ok || updates < kSpreadUpdates) {
      robustness_known_ = false;
      return std::nan("");
    }
    const Vector& theta = erls_.theta();
    const double a_scale = theta.template head<N>().cwiseAbs().maxCoeff();
    const double b_scale = theta.template tail<N>().cwiseAbs().maxCoeff();
    const Vector moved = (theta - robustness_theta_).cwiseAbs();
    const bool moving = adoptable && !(moved.template head<N>().maxCoeff() <= kRobustnessMove * a_scale &&
                                       moved.template tail<N>().maxCoeff() <= kRobustnessMove * b_scale);
    if (!robustness_known_ || moving || updates < robustness_updates_ || updates - robustness_updates_ >= kRobustnessEvery) {
      robustness_ = robustness_ratio<N>(design.controller, theta, erls_.theta_covariance(), 1.0, robustness_grid_);
      robustness_updates_ = updates;
      robustness_theta_ = theta;
      robustness_known_ = true;
    }
    return robustness_;
  }

  void copy_theta_std(Sample& s) const {
    const Vector deviation = erls_.theta_std();
    for (int k = 0; k < kParams; ++k) s.theta_std[k] = deviation(k);
  }

  /// Identification with phi(n) built from the past applied inputs (section 2): the excitation
  /// measure, the freeze on low excitation and the estimator's update. Shared by step() and replay().
  void identify_sample(double y, bool identify, Sample& s) {
    const Vector phi = arx_regressor<N>(y_past_, u_past_);
    erls_.begin_sample(phi, y, identify);
    if (settings_.estimator.friction_model) {
      const double dy = y_past_[0] - y_past_[1];
      const bool moving = std::abs(dy) > settings_.estimator.motion_speed * settings_.sample_time;
      erls_.set_motion_sign(moving ? (dy > 0.0 ? 1.0 : -1.0) : 0.0);
    }
    // u(n-1) - u(n-2), or under iv its instrument's input increment: what its update learns from.
    const double du = erls_.excitation_increment(u_past_[0] - u_past_[1]);
    excitation_ms_ += (du * du - excitation_ms_) / settings_.estimator.excitation_window;
    s.excitation = std::sqrt(excitation_ms_);
    track_noise_floor(du);
    // With the PRBS on its amplitude sets the threshold: the floor is for regulation without it.
    s.excitation_floor = prbs_enabled() ? 0.0 : std::sqrt(noise_floor_ms());
    // The output's response (EstimatorSettings::freeze_on_no_response): the average of
    // 2 dy(n) dy(n-1) / (dy(n)^2 + dy(n-1)^2), each sample's term scale-free, so a large motion
    // is forgotten within the window once it stops.
    const double dy = std::isfinite(y) ? y - y_past_[0] : 0.0;
    const double energy = dy * dy + dy_past_ * dy_past_;
    const double agreement = energy > 0.0 ? 2.0 * dy * dy_past_ / energy : -1.0;
    response_ += (agreement - response_) / settings_.estimator.response_window;
    dy_past_ = dy;
    s.response = response_;
    if (identify) {
      const EstimatorSettings& est = settings_.estimator;
      const bool frozen_before = low_excitation_count_ >= est.freeze_after;
      const double base = std::max(est.excitation_threshold > 0.0 ? est.excitation_threshold
                                                                  : std::max(prbs_.config().amplitude / 3.0, 0.01),
                                   est.excitation_over_noise * s.excitation_floor);
      const double threshold = base * (frozen_before ? est.resume_factor : 1.0);
      const bool low = s.excitation < threshold;
      const bool unresponsive = est.freeze_on_no_response && s.response < (frozen_before ? 0.2 : -0.15);
      low_excitation_count_ = (low || unresponsive) ? std::min(low_excitation_count_ + 1, est.freeze_after) : 0;
      if (awaiting_prbs_response()) {  // a model of a motor the PRBS does not move is noise
        s.ident = IdentState::no_response;
        s.e = y - erls_.theta().dot(phi);
        return;
      }
      if (!inputs_known()) {  // the regressor holds a voltage the actuator may not have applied
        s.ident = IdentState::saturated;
        s.e = y - erls_.theta().dot(phi);
        return;
      }
      const bool freeze = (est.freeze_on_low_excitation && low) || unresponsive;
      if (freeze && low_excitation_count_ >= est.freeze_after) {
        s.ident = low && est.freeze_on_low_excitation ? IdentState::frozen : IdentState::no_response;
        s.e = y - erls_.theta().dot(phi);
      } else {
        const ErlsResult result = erls_.update(phi, y);
        s.ident = result == ErlsResult::updated ? IdentState::updating : IdentState::rejected;
        s.e = erls_.prediction_error();
        if (result == ErlsResult::updated) {
          const Vector deviation = erls_.theta_std();
          for (int k = 0; k < kParams; ++k) s.theta_std[k] = deviation(k);  // copy_theta_std's, once
          supervisor_.track_convergence(settings_.supervisor, prbs_period_samples(), erls_.theta(), deviation);
          supervisor_.observe_update(erls_.theta(), deviation, settings_.supervisor, prbs_period_samples(),
                                     prbs_response_measured_ ? prbs_correlation_ : 0.0);
        }
      }
    }
  }

  /// Every input in the regressor is the voltage applied (record_applied, or below the limit).
  [[nodiscard]] bool inputs_known() const {
    return std::all_of(input_known_.begin(), input_known_.end(), [](bool known) { return known; });
  }

  /// The PRBS runs: the settings', or auto's own while it identifies again after a fall-back.
  [[nodiscard]] bool prbs_enabled() const { return settings_.prbs.enabled || supervisor_.reidentifying(); }

  /// What apply() does when the settings switch the PRBS and identification, for auto's own
  /// identification after a fall-back (Supervisor::model_mismatch) starting and ending.
  void follow_reidentification() {
    if (supervisor_.reidentifying()) {
      const double timeout = settings_.supervisor.reidentify_timeout;
      if (timeout > 0.0 && static_cast<double>(++reidentifying_samples_) * settings_.sample_time > timeout) {
        supervisor_.stop_reidentifying();
      }
    } else {
      reidentifying_samples_ = 0;
    }
    const bool now = supervisor_.reidentifying();
    if (now == reidentifying_before_) return;
    reidentifying_before_ = now;
    if (settings_.prbs.enabled) return;  // the settings' PRBS runs either way
    if (now) {
      prbs_.restart();
      reset_response_window();
      if (!settings_.identification) low_excitation_count_ = 0;
    } else {
      prbs_response_measured_ = false;
    }
  }

  /// "amplitude": "auto" is raising the amplitude and the output has not responded yet.
  [[nodiscard]] bool awaiting_prbs_response() const {
    return prbs_enabled() && settings_.prbs.auto_amplitude && !prbs_responding_;
  }

  void reset_response_window() {
    prbs_response_measured_ = false;  // a new PRBS run: the last one's correlation is history
    response_count_ = 0;
    response_sum_xy_ = 0.0;
    response_sum_yy_ = 0.0;
  }

  /// The auto amplitude's response test (docs/algorithms.md section 4): over windows of two
  /// PRBS periods, the correlation of dy(n) with the sign of the PRBS applied at n-1. A motor
  /// that moves follows the PRBS through its mechanical lag; sensor noise does not. A window
  /// without response raises the amplitude a step.
  void track_prbs_response(double y, double prbs_before) {
    if (!prbs_enabled() || prbs_before == 0.0 || !std::isfinite(y)) return;
    const double dy = y - y_past_[0];
    response_sum_xy_ += prbs_before > 0.0 ? dy : -dy;
    response_sum_yy_ += dy * dy;
    const int window = 2 * static_cast<int>(prbs_.period_bits()) * settings_.prbs.config.divider;
    if (++response_count_ < window) return;
    prbs_correlation_ =
        response_sum_yy_ > 0.0 ? response_sum_xy_ / std::sqrt(response_sum_yy_ * response_count_) : 0.0;
    prbs_response_measured_ = true;
    reset_response_window();
    if (!settings_.prbs.auto_amplitude) return;
    prbs_responding_ = prbs_correlation_ >= (prbs_responding_ ? PrbsSettings::kStalledCorrelation
                                                              : PrbsSettings::kRespondingCorrelation);
    if (!prbs_responding_) {
      auto_amplitude_ = std::min({auto_amplitude_ * PrbsSettings::kAutoAmplitudeStep, settings_.prbs.max_amplitude,
                                  settings_.voltage_limit});
      prbs_.set_amplitude(auto_amplitude_);
    }
  }

  template <std::size_t M>
  static std::array<bool, M> make_filled(bool value) {
    std::array<bool, M> a{};
    a.fill(value);
    return a;
  }

  template <class T, std::size_t M>
  static void shift(std::array<T, M>& past, T newest) {
    for (std::size_t k = M - 1; k > 0; --k) past[k] = past[k - 1];
    past[0] = newest;
  }

  /// u(n) = -s1 u(n-1) - .. - sN u(n-N) + G e (paper) or T r - G y (2dof), where
  /// (1 - z^-1) F = 1 + s1 z^-1 + .. + sN z^-N and T = t0 Ao (T r(n) with the observer at the
  /// origin). For N = 2:
  /// u(n) = (1 - alpha) u(n-1) + alpha u(n-2) + beta0 e(n) + beta1 e(n-1) + beta2 e(n-2).
  double pole_placement_law(double err, double y) const {
    const auto& c = supervisor_.controller();
    double u = output_recursion();
    if (settings_.pole_placement.form == ControllerForm::paper) {
      u += c.beta[0] * err;
      for (int k = 1; k <= N; ++k) u += c.beta[k] * err_past_[k - 1];
    } else {
      u += reference_term(c) - c.beta[0] * y;
      for (int k = 1; k <= N; ++k) u -= c.beta[k] * y_past_[k - 1];
    }
    return u;
  }

  /// The pole-placement law under the hold: its recursion with the setpoint taken as y(n).
  /// With T = beta(1) (either form's gain at rest) the sum T y(n) - beta(z) y has no constant
  /// part, so a motor at rest integrates nothing while motion still meets the law's
  /// proportional and derivative action, now about the angle where the hold began (a held
  /// output instead lets a motor without friction coast off). Continuous with the law.
  [[nodiscard]] double hold_law(double y) const {
    const auto& c = supervisor_.controller();
    double u = output_recursion();
    for (int k = 1; k <= N; ++k) u -= c.beta[k] * (y_past_[k - 1] - y);
    return u;
  }

  /// T(z^-1) r(n) of the 2dof law: T r(n) exactly when the controller has no observer filter
  /// (the paper's numbers, to the bit), else t0 (r(n) + ao1 r(n-1) + ..).
  [[nodiscard]] double reference_term(const ControllerCoefficients<N>& c) const {
    bool filtered = false;
    for (int k = 1; k < 2 * N - 1; ++k) filtered = filtered || c.t[k] != 0.0;
    if (!filtered) return c.T * settings_.setpoint;
    double u = c.t[0] * settings_.setpoint;
    for (int k = 1; k < 2 * N - 1; ++k) u += c.t[k] * r_past_[k - 1];
    return u;
  }

  /// -s1 u_c(n-1) - .. - sN u_c(n-N): the past outputs' part of the law (pole_placement_law).
  [[nodiscard]] double output_recursion() const {
    const auto& c = supervisor_.controller();
    double u = 0.0;
    for (int k = 1; k <= N; ++k) {
      const double fk = k <= N - 1 ? c.alpha[k - 1] : 0.0;
      const double fkm1 = k == 1 ? 1.0 : c.alpha[k - 2];
      u -= (fk - fkm1) * u_c_past_[k - 1];
    }
    return u;
  }

  /// How long the monitor judges a step's overshoot, in samples (at most 8192: 8 s at 1 kHz).
  [[nodiscard]] int overshoot_samples() const {
    const PolePlacementConfig& pp = settings_.pole_placement;
    const double seconds = ResponseMonitor::kOvershootSettlings * 4.0 / (std::max(pp.zeta, 0.1) * pp.wn);
    return static_cast<int>(std::min(8192.0, std::ceil(seconds / settings_.sample_time)));
  }

  /// One PRBS period in samples: the supervisor's default convergence window.
  [[nodiscard]] int prbs_period_samples() const {
    return static_cast<int>(prbs_.period_bits()) * settings_.prbs.config.divider;
  }

  LoopSettings settings_;
  Estimator<N> erls_;  ///< ERLS or IV (estimator.method); the name is the paper's estimator
  Prbs prbs_;
  DigitalPd pd_;
  Supervisor<N> supervisor_;  ///< validity, last good controller, convergence, mode switch
  RobustnessGrid robustness_grid_;  ///< the frequencies robustness_ratio() checks, for this zeta, wn
  double robustness_ = std::nan("");  ///< the last evaluation (design_robustness)
  int robustness_updates_ = 0;        ///< spread_updates() at it
  Vector robustness_theta_ = Vector::Zero();  ///< the estimate at it
  bool robustness_known_ = false;

  std::int64_t n_ = 0;
  std::array<double, N> y_past_{};    ///< y(n-1) ..
  std::array<double, N> u_past_{};    ///< applied u(n-1) .. (the regressor's input)
  std::array<bool, N> input_known_ = make_filled<N>(true);  ///< u_past_[k] is what the actuator applied
  std::array<double, N> u_c_past_{};  ///< controller output, saturated, (n-1) ..
  std::array<double, N> err_past_{};  ///< r - y at (n-1) ..
  std::array<double, 2 * N - 2> r_past_{};  ///< r(n-1) .. for the 2dof reference filter T = t0 Ao

  double prbs_past_ = 0.0;  ///< the PRBS part of u(n-1), V
  double auto_amplitude_ = 0.0;
  bool prbs_responding_ = false;
  int response_count_ = 0;
  double response_sum_xy_ = 0.0;
  double response_sum_yy_ = 0.0;
  double prbs_correlation_ = 0.0;
  bool prbs_response_measured_ = false;  ///< prbs_correlation_ is of the PRBS running now

  double excitation_ms_ = 0.0;
  ResponseMonitor monitor_;
  /// The running design's own step overshoot (designed_step_overshoot), computed when a step
  /// the monitor judges starts.
  double designed_step_ = std::nan("");
  bool reidentifying_before_ = false;
  std::int64_t reidentifying_samples_ = 0;  ///< samples of the current re-identification (supervisor.reidentify_timeout)
  // The excitation measure's noise floor (track_noise_floor).
  static constexpr std::int64_t kNoiseFloorBlocks = 8;
  std::array<double, kNoiseFloorBlocks> floor_block_means_{};
  std::int64_t floor_blocks_ = 0;         ///< blocks completed since the floor started again
  std::int64_t floor_block_samples_ = 0;  ///< samples in the current block
  double floor_block_sum_ = 0.0;          ///< sum of du^2 over them, V^2
  double floor_start_ms_ = 0.0;           ///< the excitation measure when the floor started again, V^2
  bool floor_prbs_on_ = false;
  ActiveController floor_active_ = ActiveController::pd;
  int low_excitation_count_ = 0;
  double response_ = 0.0;  ///< exponential average of the increments' agreement
  double dy_past_ = 0.0;
  bool replay_identifying_ = false;

  double filtered_error_ = 0.0;  ///< r - y filtered over kErrorFilterTime, rad
  double filtered_speed_ = 0.0;  ///< (y(n) - y(n-1)) / Ts filtered over kHoldTime, rad/s
  double hold_setpoint_ = 0.0;
  int in_band_samples_ = 0;
  bool holding_ = false;
  double held_u_friction_ = 0.0;
  double hold_start_error_ = 0.0;
};

/// A loop whose order is chosen at run time (from estimator.order).
class AnyLoop {
 public:
  explicit AnyLoop(const LoopSettings& settings)
      : loop_(settings.estimator.order == 3 ? Variant(std::in_place_type<SelfTuningLoop<3>>, settings)
                                            : Variant(std::in_place_type<SelfTuningLoop<2>>, settings)) {}

  /// Real-time safe.
  Sample step(double y, bool hold_off = false) {
    return std::visit([y, hold_off](auto& loop) { return loop.step(y, hold_off); }, loop_);
  }
  Sample replay(double y, double u, bool identify, double r = 0.0, double prbs = 0.0, bool held_saturated = false) {
    return std::visit([=](auto& loop) { return loop.replay(y, u, identify, r, prbs, held_saturated); }, loop_);
  }
  /// Real-time safe.
  void record_applied(double volts, bool measured = true) {
    std::visit([=](auto& loop) { loop.record_applied(volts, measured); }, loop_);
  }
  /// Real-time safe.
  bool apply(const LoopCommand& command) {
    return std::visit([&](auto& loop) { return loop.apply(command); }, loop_);
  }
  [[nodiscard]] const LoopSettings& settings() const {
    return std::visit([](const auto& loop) -> const LoopSettings& { return loop.settings(); }, loop_);
  }
  [[nodiscard]] int order() const { return settings().estimator.order; }

 private:
  using Variant = std::variant<SelfTuningLoop<2>, SelfTuningLoop<3>>;
  Variant loop_;
};

}  // namespace selftune
