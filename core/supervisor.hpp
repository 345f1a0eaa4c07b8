#pragma once
// Supervisor: the judgement of each new design, the last good controller, the convergence
// tracker and the mode switch with its bumpless hand-overs (docs/algorithms.md section 8).
// SelfTuningLoop (core/loop.hpp) calls it every sample; it holds no settings of its own, the
// loop passes the current SupervisorConfig, so a command between samples changes it at once.

#include <Eigen/Core>

#include <concepts>
#include <limits>

#include "core/pd.hpp"
#include "core/pole_placement.hpp"
#include "core/sample.hpp"
#include "core/settings.hpp"

namespace selftune {

/// The supervisor of an order-N loop. Real-time safe: fixed-size state, no allocation, no I/O.
template <int N>
class Supervisor {
 public:
  static constexpr int kParams = 2 * N;
  using Vector = Eigen::Matrix<double, kParams, 1>;

  /// A root of the controller's F (its poles other than the integrator) farther out than this
  /// is refused: at 1 the controller diverges on its own, and near -1 it rings at the Nyquist
  /// rate with a gain that grows without bound.
  static constexpr double kMaxControllerPole = 0.98;
  /// The plant-sign check's confidence: |B(1)| above this many times the sum of the b
  /// estimates' deviations (a bound on B(1)'s own).
  static constexpr double kSignConfidence = 3.0;
  /// ... and the PRBS response's correlation at least this far on the other side of 0: the
  /// auto amplitude's "responding" level (PrbsSettings::kRespondingCorrelation).
  static constexpr double kSignCorrelation = PrbsSettings::kRespondingCorrelation;
  /// suggested_order(): the share of refused designs, and the windows it is averaged over.
  static constexpr double kMisfitShare = 0.75;
  static constexpr double kMisfitWindows = 4.0;
  static constexpr double kMisfitCleared = 0.25;
  /// The performance monitor's fall-back that ends auto's hand-backs: after the second since the
  /// mode was chosen the PD stays.
  static constexpr int kMaxFallbacks = 2;
  /// Convergence by uncertainty: a window counts as steady, however much the estimate moved,
  /// when the design is robust to twice supervisor.robust_sigmas deviations of it.
  static constexpr double kRobustSteady = 0.5;
  /// The share of a run of refused designs at the voltage limit that makes it model_invalid().
  static constexpr double kInvalidSaturatedShare = 0.1;

  /// Judges this sample's design from the estimate theta = [a1 .. aN, b1 .. bN] in the order of
  /// DesignVerdict: ok when theta and the design are finite, rcond >= min_rcond, the DC gain B(1)
  /// has the sign config.gain_sign, every root of F lies within kMaxControllerPole and the design
  /// is robust: `robustness` (robustness_ratio for one deviation; NaN when the uncertainty is not
  /// known, which is not judged) times config.robust_sigmas below 1. An ok design becomes the
  /// controller, the "last good" one, unless `learning` (identification on and not converged:
  /// an estimate still on its way, which an order-2 fit of a motor it cannot describe may never
  /// leave). Any other keeps the last good controller (kept across reset()); a design refused
  /// as not_robust leaves convergence alone (the estimate is no worse than it was, only not
  /// precise enough for this design), every other refusal clears it. Returns the verdict, which
  /// choose() also uses.
  DesignVerdict observe_design(const DesignResult<N>& design, const Vector& theta, const SupervisorConfig& config,
                               bool learning = false, double robustness = std::numeric_limits<double>::quiet_NaN()) {
    robustness_ = robustness;
    verdict_ = judge(design, theta, config, robustness);
    valid_ = verdict_ == DesignVerdict::ok;
    window_designs_ok_ = window_designs_ok_ && valid_;
    invalid_run_ = valid_ || verdict_ == DesignVerdict::not_robust ? 0 : invalid_run_ + 1;
    if (invalid_run_ == 0) invalid_saturated_ = 0;
    sign_contradicted_ =
        sign_samples_ > 0 && sign_samples_ >= sign_samples_needed_ && sign_gain_ * config.gain_sign < 0.0;
    // While the order is found wrong (suggested_order) no design of it is adopted: a fit that
    // cannot describe the motor is biased, however small its variance says the error is.
    if (valid_ && !misfit_found_ && !(learning && !converged_)) {
      controller_ = design.controller;
      have_controller_ = true;
    } else if (verdict_ != DesignVerdict::not_robust) {
      converged_ = false;
    }
    return verdict_;
  }

  /// After each committed estimator update: counts consecutive updates whose B(1) has the sign
  /// opposite to config.gain_sign by more than kSignConfidence deviations while the measured
  /// response to the PRBS (`prbs_correlation`, the loop's correlation of dy(n) with the PRBS's
  /// sign at n-1; 0 when not measured) says the same by at least kSignCorrelation. The estimate
  /// alone is not enough: an order-2 fit of a motor it cannot describe can be confidently wrong
  /// for a moment. Two convergence windows of such updates (`default_window` when
  /// converge_window is 0) confirm it: then plant_sign_contradicted() until an update no longer
  /// does, or the settings' sign agrees.
  void observe_update(const Vector& theta, const Vector& theta_std, const SupervisorConfig& config,
                      int default_window, double prbs_correlation) {
    double gain = 0.0, deviation = 0.0;
    for (int k = 0; k < N; ++k) {
      gain += theta(N + k);
      deviation += theta_std(N + k);
    }
    // Written so that NaN deviations (no residuals yet) never confirm anything.
    const bool contradicts = gain * config.gain_sign < 0.0 && std::abs(gain) > kSignConfidence * deviation &&
                             prbs_correlation * config.gain_sign <= -kSignCorrelation;
    sign_samples_ = contradicts ? sign_samples_ + 1 : 0;
    sign_gain_ = gain;
    sign_samples_needed_ = 2 * (config.converge_window > 0 ? config.converge_window : default_window);
    invalid_window_ = sign_samples_needed_ / 2;
    // The design of the sample before this update: a stable controller (accepted, or refused
    // only for the uncertainty) or an unstable one? Other refusals (ill-conditioned, gain sign)
    // say nothing about the order.
    if (verdict_ == DesignVerdict::ok || verdict_ == DesignVerdict::not_robust ||
        verdict_ == DesignVerdict::unstable_controller) {
      const double unstable = verdict_ == DesignVerdict::unstable_controller ? 1.0 : 0.0;
      misfit_share_ += (unstable - misfit_share_) / (kMisfitWindows * 0.5 * sign_samples_needed_);
      // Hysteresis: found at kMisfitShare, over only once the share has fallen to kMisfitCleared
      // (an identification's first transient can refuse a run of designs that a fit of the
      // right order no longer does once it has settled).
      misfit_found_ = misfit_found_ ? misfit_share_ > kMisfitCleared : misfit_share_ >= kMisfitShare;
    }
  }

  /// Each sample's output after choose(): whether it reached the voltage limit.
  void observe_output(bool saturated) { invalid_saturated_ += invalid_run_ > 0 && saturated; }

  /// Every design for a convergence window (of samples) was refused for anything but its
  /// robustness, and the output reached its limit on kInvalidSaturatedShare of those samples:
  /// the estimate says the plant changed and the running loop struggles with it (an
  /// adversarial session: La 0.56 mH -> 0.2 H under the PRBS refused 588 of the next 601
  /// designs, and the old controller, kept, cycled rail to rail +-1.5 rad, at the limit on 269
  /// samples). A load's kick refuses designs for a while too (a 0.1 N m load for 10 s), but the
  /// loop holds it without saturating, as at 0.5 ms an identification's transient.
  [[nodiscard]] bool model_invalid() const {
    return invalid_window_ > 0 && invalid_run_ >= invalid_window_ &&
           static_cast<double>(invalid_saturated_) >= kInvalidSaturatedShare * static_cast<double>(invalid_run_);
  }

  /// The order to identify instead, or 0: at order 2, when the designs of the updates were
  /// refused as unstable_controller on kMisfitShare of those with a controller judged (ok,
  /// not_robust or unstable_controller; an average over about the last kMisfitWindows
  /// convergence windows of them). An order-2 fit of a motor with a visible electrical pole (La
  /// at fast sampling) puts the controller's own root outside the unit circle on nearly every
  /// update; order 3 describes it and designs a stable controller. Holds until the share falls
  /// to kMisfitCleared, the estimator is reset or identification is switched on again
  /// (restart_identification): a few later updates that happen to find a stable controller do
  /// not make the fit right.
  [[nodiscard]] int suggested_order() const { return N == 2 && misfit_found_ ? 3 : 0; }

  /// Identification was switched on: the order suggestion is for this run's evidence.
  void restart_identification() {
    misfit_share_ = 0.0;
    misfit_found_ = false;
  }

  /// After each estimator update. Converged after two consecutive steady windows. A window is
  /// steady when the last design (observe_design's) is not refused as not_robust and either
  /// the window moved the a- and the b-part of the estimate by less than the tolerance,
  /// relative to the part's largest magnitude, or every design of the window was accepted and
  /// the last is robust to twice config.robust_sigmas deviations (robustness below
  /// kRobustSteady / robust_sigmas): convergence by uncertainty, for an estimate that noise
  /// keeps moving but that is precise enough; a smooth estimate too uncertain for its design
  /// does not converge. After a fall-back only the second counts (with robust_sigmas 0, only
  /// the first): a model handed back must be precise, not merely still. With converge_max_std,
  /// each estimate's deviation must also be below that fraction of the same magnitude. The
  /// window is config.converge_window, or `default_window` (one PRBS period) when that is 0.
  /// `theta_std` is called, only at the end of a window and only with converge_max_std > 0,
  /// for the estimates' standard deviations (a Vector).
  template <class ThetaStd>
    requires std::invocable<const ThetaStd&>
  void track_convergence(const SupervisorConfig& config, int default_window, const Vector& theta,
                         const ThetaStd& theta_std) {
    const int window = config.converge_window > 0 ? config.converge_window : default_window;
    if (++converge_count_ < window) return;
    converge_count_ = 0;
    const Vector change = theta - snapshot_;
    const double a_scale = theta.template head<N>().cwiseAbs().maxCoeff();
    const double b_scale = theta.template tail<N>().cwiseAbs().maxCoeff();
    const double a_change = change.template head<N>().cwiseAbs().maxCoeff();
    const double b_change = change.template tail<N>().cwiseAbs().maxCoeff();
    const double tol = config.converge_tolerance;
    const double sigmas = config.robust_sigmas;
    // Every design of the window accepted, the last one robust with room to spare: false while
    // the uncertainty is unknown (NaN).
    const bool precise = sigmas > 0.0 && window_designs_ok_ && robustness_ * sigmas < kRobustSteady;
    window_designs_ok_ = true;
    const bool too_uncertain = sigmas > 0.0 && robustness_ * sigmas >= 1.0;
    // After a fall-back the model has failed once: it is handed back only when precise (with
    // the robustness check off, as before it, when still).
    const bool still = (fallback_ == MonitorVerdict::ok || !(sigmas > 0.0)) && a_change < tol * a_scale &&
                       b_change < tol * b_scale;
    bool steady = !too_uncertain && (still || precise);
    if (const double max_std = config.converge_max_std; max_std > 0.0) {
      const Vector deviation = theta_std();
      // Written so that a NaN deviation (no residuals yet) does not count as small.
      for (int k = 0; k < kParams; ++k) steady = steady && deviation(k) < max_std * (k < N ? a_scale : b_scale);
    }
    converge_good_windows_ = steady ? converge_good_windows_ + 1 : 0;
    if (converge_good_windows_ >= 2) {
      converged_ = true;
      if (!fallback_final_) {
        fallback_ = MonitorVerdict::ok;  // a model of the plant as it is now: hand back
        reidentifying_ = false;
      }
    }
    snapshot_ = theta;
  }

  /// The same with the deviations given.
  void track_convergence(const SupervisorConfig& config, int default_window, const Vector& theta,
                         const Vector& theta_std) {
    track_convergence(config, default_window, theta, [&theta_std]() -> const Vector& { return theta_std; });
  }

  /// The controller for this sample: `hold_off` forces off; off, pd; adaptive once a controller
  /// exists, else the PD; auto adaptive while converged and the last observe_design() valid,
  /// else the PD. A hand-over to the PD is bumpless: from the adaptive controller it continues
  /// from its last output `u_c_previous` and error `err_previous`, from off from 0 V.
  ActiveController choose(Mode mode, bool hold_off, DigitalPd& pd, double u_c_previous, double err_previous) {
    ActiveController active = ActiveController::pd;
    switch (hold_off ? Mode::off : mode) {
      case Mode::off: active = ActiveController::off; break;
      case Mode::pd: active = ActiveController::pd; break;
      case Mode::adaptive:
        active = have_controller_ && fallback_ == MonitorVerdict::ok ? ActiveController::adaptive
                                                                     : ActiveController::pd;
        break;
      case Mode::automatic: {
        // The hand-over needs a converged estimate and an ok design. Once running, the adaptive
        // law stays on its last good controller through refused designs, as in adaptive: a
        // refusal says the new estimate is bad, not the running loop, which the performance
        // monitor judges. A load kicks an estimate without an offset term; auto used to leave
        // for the PD, which without integral action held the motor 2.7 rad off (an adversarial
        // session). An order found wrong (misfit) blocks the hand-over, not a running loop: an
        // identification's transient at 0.5 ms found it and cleared it five times in 12 s, and
        // auto left a loop that ran as designed each time.
        const bool running =
            active_ == ActiveController::adaptive && have_controller_ && !estimator_reset_ && !model_invalid();
        const bool ready = (running || (converged_ && valid_ && !misfit_found_)) && fallback_ == MonitorVerdict::ok;
        if (ready) estimator_reset_ = false;
        active = ready ? ActiveController::adaptive : ActiveController::pd;
        break;
      }
    }
    if (active == ActiveController::pd && active_ == ActiveController::adaptive) {
      pd.track(u_c_previous, err_previous);  // bumpless back to PD
    } else if (active == ActiveController::pd && active_ == ActiveController::off) {
      pd.track(0.0, err_previous);
    }
    active_ = active;
    return active;
  }

  /// The performance monitor found the running adaptive loop unlike its design (`why`): the
  /// model is wrong. Falls back to the PD until identification converges again; in auto with
  /// config.reidentify, the loop identifies again on its own meanwhile (reidentifying()). The
  /// convergence so far is history. Nothing when already fallen back. The kMaxFallbacks-th
  /// fall-back of the monitor (invalid_model does not count) since the mode was chosen, with no
  /// step answered as designed between them (model_proven()), is final (fallback_final()): the
  /// PD stays until a mode is chosen, since the hand-backs bring back designs that fail again
  /// (a plant the model cannot describe, backlash that the design's fast poles excite).
  void model_mismatch(MonitorVerdict why, Mode mode, const SupervisorConfig& config) {
    if (why == MonitorVerdict::ok || fallback_ != MonitorVerdict::ok) return;
    fallback_ = why;
    // An invalid model is what identifying again is for, not a design that failed on the plant.
    if (why != MonitorVerdict::invalid_model) ++fallbacks_;
    fallback_final_ = fallbacks_ >= kMaxFallbacks;
    reidentifying_ = mode == Mode::automatic && config.reidentify && !fallback_final_;
    converged_ = false;
    converge_count_ = 0;
    converge_good_windows_ = 0;
  }

  /// The running adaptive loop answered a step as designed (ResponseMonitor::answered_step()):
  /// a later fall-back is a new fault, not the same model failing again, and counts from one.
  void model_proven() {
    if (fallback_ == MonitorVerdict::ok && active_ == ActiveController::adaptive) fallbacks_ = 0;
  }

  /// Auto has identified again for config.reidentify_timeout without converging: the PRBS
  /// stops, the fall-back stays (the PD runs).
  void stop_reidentifying() { reidentifying_ = false; }

  /// The user chose a mode: a fall-back is over (in adaptive with identification off nothing
  /// else would end it).
  void clear_fallback() {
    fallback_ = MonitorVerdict::ok;
    fallback_final_ = false;
    fallbacks_ = 0;
    reidentifying_ = false;
  }

  /// The estimator went back to theta0 (`theta`): identification has to converge again. The
  /// last good controller stays.
  void reset(const Vector& theta) {
    converged_ = false;
    estimator_reset_ = true;  // auto's running adaptive loop goes back to the PD
    sign_samples_ = 0;
    sign_contradicted_ = false;
    misfit_share_ = 0.0;
    misfit_found_ = false;
    converge_count_ = 0;
    converge_good_windows_ = 0;
    snapshot_ = theta;
  }

  [[nodiscard]] const ControllerCoefficients<N>& controller() const { return controller_; }
  [[nodiscard]] bool has_controller() const { return have_controller_; }
  [[nodiscard]] bool converged() const { return converged_; }
  [[nodiscard]] bool estimate_valid() const { return valid_; }
  /// The last observed design's robustness ratio for one deviation, NaN when unknown.
  [[nodiscard]] double robustness() const { return robustness_; }
  /// Identification confirms the plant's gain sign is the opposite of the settings' (observe_update).
  [[nodiscard]] bool plant_sign_contradicted() const { return sign_contradicted_; }
  [[nodiscard]] ActiveController active() const { return active_; }
  /// Why the adaptive controller was left (model_mismatch), ok when it was not.
  [[nodiscard]] MonitorVerdict fallback() const { return fallback_; }
  /// The last fall-back was the kMaxFallbacks-th since the mode was chosen: no hand-back.
  [[nodiscard]] bool fallback_final() const { return fallback_final_; }
  /// Auto is identifying again, PRBS on, after a fall-back (model_mismatch).
  [[nodiscard]] bool reidentifying() const { return reidentifying_; }
  /// Consecutive steady windows so far.
  [[nodiscard]] int steady_windows() const { return converge_good_windows_; }

 private:
  static DesignVerdict judge(const DesignResult<N>& design, const Vector& theta, const SupervisorConfig& config,
                             double robustness) {
    const ControllerCoefficients<N>& c = design.controller;
    bool finite = theta.allFinite() && std::isfinite(c.T);
    for (double v : c.beta) finite = finite && std::isfinite(v);
    for (double v : c.alpha) finite = finite && std::isfinite(v);
    if (!finite) return DesignVerdict::not_finite;
    if (!design.ok) return DesignVerdict::ill_conditioned;
    double gain = 0.0;
    for (int k = 0; k < N; ++k) gain += theta(N + k);
    if (!(gain * config.gain_sign > 0.0)) return DesignVerdict::wrong_gain_sign;
    std::array<double, N> f{};
    f[0] = 1.0;
    for (int k = 1; k < N; ++k) f[k] = c.alpha[k - 1];
    if (!roots_inside(f, kMaxControllerPole)) return DesignVerdict::unstable_controller;
    if (config.robust_sigmas > 0.0 && robustness * config.robust_sigmas >= 1.0) return DesignVerdict::not_robust;
    return DesignVerdict::ok;
  }

  ControllerCoefficients<N> controller_{};
  bool have_controller_ = false;
  bool valid_ = false;
  DesignVerdict verdict_ = DesignVerdict::not_finite;
  double robustness_ = std::numeric_limits<double>::quiet_NaN();  ///< of the last observed design
  bool window_designs_ok_ = true;  ///< every design observed in this convergence window was ok
  ActiveController active_ = ActiveController::off;

  int sign_samples_ = 0;          ///< consecutive updates contradicting gain_sign
  int sign_samples_needed_ = 0;   ///< two convergence windows, as of the last update
  double sign_gain_ = 0.0;        ///< B(1) at the last update
  bool sign_contradicted_ = false;
  double misfit_share_ = 0.0;  ///< average of updates after a design refused as unstable_controller
  bool misfit_found_ = false;  ///< misfit_share_ reached kMisfitShare in this identification run

  MonitorVerdict fallback_ = MonitorVerdict::ok;
  int fallbacks_ = 0;            ///< since the mode was chosen
  bool fallback_final_ = false;  ///< the kMaxFallbacks-th: the PD stays until a mode is chosen
  bool reidentifying_ = false;

  bool converged_ = false;
  bool estimator_reset_ = false;  ///< reset() since auto last chose adaptive: no model to keep running
  int invalid_run_ = 0;     ///< consecutive designs refused for anything but not_robust
  int invalid_window_ = 0;  ///< the convergence window, samples, as of the last update
  int invalid_saturated_ = 0;  ///< samples of the current invalid run whose output saturated
  int converge_count_ = 0;
  int converge_good_windows_ = 0;
  Vector snapshot_ = Vector::Zero();
};

}  // namespace selftune
