#pragma once
// The loop's estimator (docs/algorithms.md section 3): ERLS, or recursive instrumental variables
// started from ERLS (estimator.method), and the standard deviation of each estimate.

#include <Eigen/Core>

#include <algorithm>
#include <array>
#include <cmath>

#include "core/erls.hpp"
#include "core/friction_model.hpp"
#include "core/iv.hpp"
#include "core/settings.hpp"
#include "core/uncertainty.hpp"

namespace selftune {

/// Estimates theta = [a1 .. aN, b1 .. bN] from the loop's samples. With method erls it is the
/// paper's ERLS alone. With iv, ERLS runs beside the IV: its estimate is the one reported until
/// the IV has kIvStartUpdates updates, and it drives the IV's auxiliary model until then.
/// With estimator.friction_model, an ERLS with phi extended by the sign of the measured speed
/// (and 1, with estimator.offset_model; section 9) runs instead, and theta() is its linear part.
/// Every function is real-time safe.
template <int N>
class Estimator {
 public:
  static constexpr int kParams = 2 * N;
  using Vector = Eigen::Matrix<double, kParams, 1>;
  using Matrix = Eigen::Matrix<double, kParams, kParams>;

  /// The IV takes over after 5 N updates (10 at order 2): before, its instrument's model would be
  /// an ERLS estimate from fewer samples than a few times its 2N parameters.
  static constexpr int kIvStartUpdates = 5 * N;
  /// Time constant, in samples, of the auxiliary model's lag behind the IV estimate: Young's
  /// filtered copy, so the instrument does not follow the latest noise through the estimate.
  static constexpr double kAuxiliaryLag = 5.0;

  /// Takes validated settings and restarts from theta0.
  void configure(const LoopSettings& settings, const Vector& theta0) {
    erls_.configure(settings.estimator.erls, theta0);
    erls_spread_.reset();
    coulomb_.configure(settings.estimator.erls, theta0);
    coulomb_offset_.configure(settings.estimator.erls, theta0);
    linear_theta_ = theta0;
    take(settings);
    restart_iv();
  }

  /// Takes new settings without losing the estimate (theta0 and delta wait for reset()). A
  /// switch to iv starts the IV from the current ERLS estimate.
  /// A switch of the friction model either way carries the linear estimate over, with P(0).
  void retune(const LoopSettings& settings, const Vector& theta0) {
    const bool iv_before = iv_on();
    const bool friction_before = friction_on_;
    const bool offset_before = offset_on_;
    const Vector current = theta();
    erls_.retune(settings.estimator.erls, theta0);
    coulomb_.retune(settings.estimator.erls, theta0);
    coulomb_offset_.retune(settings.estimator.erls, theta0);
    take(settings);
    if (friction_on_ && (!friction_before || offset_on_ != offset_before)) {
      if (offset_on_) {
        coulomb_offset_.start_from(current);
      } else {
        coulomb_.start_from(current);
      }
      linear_theta_ = current;
    } else if (!friction_on_ && friction_before) {
      erls_.start_from(current);
      erls_spread_.reset();
    }
    if (iv_on() && !iv_before) restart_iv();
  }

  /// Back to theta0 and P(0), no data.
  void reset() {
    erls_.reset();
    erls_spread_.reset();
    coulomb_.reset();
    coulomb_offset_.reset();
    linear_theta_ = coulomb_.linear();
    restart_iv();
  }

  /// The friction-aware model's sign term for this sample: -1, 0 (at rest) or +1, the sign of
  /// the measured speed over the last interval. Call before update().
  void set_motion_sign(double sign) { motion_sign_ = sign; }

  /// Every sample, before update(): the iv method's prefilter and auxiliary loop. `phi` is the
  /// raw regressor phi(n), `y` the reading y(n) (a non-finite one stands as y(n-1)), `identify`
  /// whether identification runs at this sample (updates or frozen).
  void begin_sample(const Vector& phi, double y, bool identify) {
    y_ = std::isfinite(y) ? y : -phi(0);
    instrument_.filter(y_, phi(N));  // also under erls, so that a switch to iv finds it settled
    if (!iv_on() || !identify) {
      auxiliary_running_ = false;
    } else if (!auxiliary_running_) {
      instrument_.start(phi, r_previous_, prbs_previous_);
      auxiliary_running_ = true;
    }
  }

  /// The input increment the low-excitation freeze measures, given the regressor's u(n-1) - u(n-2):
  /// under iv, while its auxiliary loop runs, that loop's ux(n-1) - ux(n-2) instead. The IV
  /// learns only from what the setpoint and the PRBS put into its instrument: without them the
  /// instrument is constant, P grows in every other direction and the update would follow the
  /// noise, however much of it the feedback puts into u. Call after begin_sample().
  [[nodiscard]] double excitation_increment(double u_increment) const {
    return iv_on() && auxiliary_running_ ? instrument_.input_increment() : u_increment;
  }

  /// One update with phi(n) and y(n): ERLS, and with iv the IV too. Returns the result of the
  /// estimator whose estimate is reported.
  ErlsResult update(const Vector& phi, double y) {
    if (friction_on_) {
      const ErlsResult result =
          offset_on_ ? coulomb_offset_.update(phi, motion_sign_, y) : coulomb_.update(phi, motion_sign_, y);
      if (result == ErlsResult::updated) linear_theta_ = offset_on_ ? coulomb_offset_.linear() : coulomb_.linear();
      return result;
    }
    error_ = y - theta().dot(phi);
    const double lambda = erls_.config().lambda;
    const double q = phi.dot(erls_.covariance() * phi);
    const ErlsResult erls_result = erls_.update(phi, y);
    if (erls_result == ErlsResult::updated) erls_spread_.add(phi, erls_.prediction_error(), lambda + q, lambda);
    if (!iv_on()) return erls_result;
    const Vector zeta = instrument_.instrument();
    const ErlsResult iv_result = iv_.update(instrument_.regressor(), zeta, instrument_.output());
    if (iv_result == ErlsResult::updated) {
      iv_spread_.add(zeta, iv_.prediction_error(), iv_.last_denominator(), lambda);
      iv_updates_ = std::min(iv_updates_ + 1, kIvStartUpdates);
    }
    return iv_reporting() ? iv_result : erls_result;
  }

  /// End of every sample: the setpoint r(n) and the PRBS part prbs(n) of the applied input,
  /// which drive the auxiliary loop.
  void record_input(double r, double prbs) {
    if (iv_on() && auxiliary_running_) {
      if (iv_reporting()) {
        theta_aux_ += (iv_.theta() - theta_aux_) / kAuxiliaryLag;
      } else {
        theta_aux_ = erls_.theta();
      }
      const double x = instrument_.advance(theta_aux_, r, prbs);
      // A model whose loop strays (an early estimate, an unstable one) restarts from the
      // measurements at the next sample rather than feed an instrument that has grown without bound.
      if (!(std::abs(x - y_) <= 1.0 + std::abs(y_))) auxiliary_running_ = false;
    }
    r_previous_ = r;
    prbs_previous_ = prbs;
  }

  /// The reported estimate (with the friction model its linear part).
  [[nodiscard]] const Vector& theta() const {
    if (friction_on_) return linear_theta_;
    return iv_reporting() ? iv_.theta() : erls_.theta();
  }
  /// Trace of the reported estimator's P (the IV's is that of the prefiltered data).
  [[nodiscard]] double covariance_trace() const {
    if (friction_on_) return offset_on_ ? coulomb_offset_.covariance_trace() : coulomb_.covariance_trace();
    return iv_reporting() ? iv_.covariance().trace() : erls_.covariance_trace();
  }
  /// The last update's a-priori error y(n) - theta' phi(n), rad.
  [[nodiscard]] double prediction_error() const {
    if (friction_on_) return offset_on_ ? coulomb_offset_.prediction_error() : coulomb_.prediction_error();
    return iv_on() ? error_ : erls_.prediction_error();
  }
  /// Standard deviation of each reported estimate (section 3.2); NaN before any update.
  [[nodiscard]] Vector theta_std() const {
    if (friction_on_) return offset_on_ ? coulomb_offset_.linear_std() : coulomb_.linear_std();
    return iv_reporting() ? iv_spread_.deviation(iv_.covariance()) : erls_spread_.deviation(erls_.covariance());
  }
  /// Updates the reported estimate's covariance is computed from, since the estimator's reset.
  [[nodiscard]] int spread_updates() const {
    if (friction_on_) return offset_on_ ? coulomb_offset_.spread_updates() : coulomb_.spread_updates();
    return iv_reporting() ? iv_spread_.updates() : erls_spread_.updates();
  }
  /// The covariance of the reported estimate (section 3.2); NaN before any update.
  [[nodiscard]] Matrix theta_covariance() const {
    if (friction_on_) return offset_on_ ? coulomb_offset_.linear_covariance() : coulomb_.linear_covariance();
    return iv_reporting() ? iv_spread_.covariance(iv_.covariance()) : erls_spread_.covariance(erls_.covariance());
  }
  /// The friction model's Coulomb friction f and offset u0 as volts of input (section 9); both 0
  /// without the model, u0 0 without the offset term.
  [[nodiscard]] std::array<double, 2> friction_volts() const {
    if (!friction_on_) return {0.0, 0.0};
    return offset_on_ ? coulomb_offset_.volts() : coulomb_.volts();
  }
  [[nodiscard]] bool friction_model() const { return friction_on_; }
  [[nodiscard]] EstimatorMethod method() const { return method_; }
  /// True once the IV's estimate is the one reported.
  [[nodiscard]] bool iv_reporting() const { return iv_on() && iv_updates_ >= kIvStartUpdates; }

 private:
  [[nodiscard]] bool iv_on() const { return method_ == EstimatorMethod::iv; }

  void take(const LoopSettings& settings) {
    method_ = settings.estimator.method;
    friction_on_ = settings.estimator.friction_model;
    offset_on_ = settings.estimator.offset_model;
    iv_.retune(settings.estimator.erls);
    const double tau = settings.estimator.iv_prefilter;
    instrument_.configure(tau > 0.0 ? std::exp(-settings.sample_time / tau) : 0.0, settings.pd,
                          settings.voltage_limit);
  }

  void restart_iv() {
    iv_.reset(erls_.theta());
    iv_spread_.reset();
    iv_updates_ = 0;
    auxiliary_running_ = false;
  }

  EstimatorMethod method_ = EstimatorMethod::erls;
  Erls<kParams> erls_;
  EstimateSpread<kParams> erls_spread_;
  RecursiveIv<kParams> iv_;
  EstimateSpread<kParams> iv_spread_;
  IvInstrument<N> instrument_;
  Vector theta_aux_ = Vector::Zero();
  int iv_updates_ = 0;
  bool auxiliary_running_ = false;
  double y_ = 0.0;  ///< y(n), finite
  double r_previous_ = 0.0;
  double prbs_previous_ = 0.0;
  double error_ = 0.0;

  bool friction_on_ = false;
  bool offset_on_ = false;
  FrictionArx<N, 1> coulomb_;
  FrictionArx<N, 2> coulomb_offset_;
  Vector linear_theta_ = Vector::Zero();  ///< the friction model's [a, b]
  double motion_sign_ = 0.0;
};

}  // namespace selftune
