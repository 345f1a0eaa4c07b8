#pragma once
// Exponentially weighted recursive least squares, paper eq 7-11 (docs/algorithms.md section 3),
// with the covariance-windup guards of section 3.

#include <Eigen/Core>

#include <cmath>
#include <optional>
#include <string>

#include "core/validation.hpp"

namespace selftune {

enum class Forgetting {
  /// Paper eq 11: P = (P - k phi' P) / lambda. Forgets in every direction, so without
  /// excitation P grows like lambda^-n; the freeze and the trace bound below contain it.
  exponential,
  /// Kulhavy's directional forgetting: old information is forgotten only along the incoming
  /// regressor, so directions that receive no data keep their covariance and P stays
  /// bounded without excitation. Changes the estimates of an excited run slightly.
  directional,
};

struct ErlsConfig {
  double lambda = 0.95;  ///< forgetting factor, (0, 1]; memory about 1/(1 - lambda) samples
  double delta = 1e-3;   ///< P(0) = I / delta, delta > 0
  Forgetting forgetting = Forgetting::exponential;
  /// Upper bound on trace(P) as a multiple of trace(P(0)) = Np / delta; P is scaled down to
  /// it when an update would exceed it. >= 1. A backstop behind the low-excitation freeze:
  /// loose, because an ill-conditioned but exciting run (order 3 at a short Ts) legitimately
  /// reaches about 100 trace(P(0)), and a uniform scale-down would stall it.
  double trace_bound_factor = 1e4;

  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix = "estimator.") const {
    if (auto e = detail::check_range(prefix + "lambda", lambda, 0.0, 1.0, false, true)) return e;
    if (auto e = detail::check_range(prefix + "delta", delta, 1e-12, 1e12, true, true)) return e;
    if (auto e = detail::check_range(prefix + "trace_bound_factor", trace_bound_factor, 1.0, 1e12, true, true)) return e;
    return std::nullopt;
  }
};

enum class ErlsResult {
  updated,    ///< estimate and covariance committed
  rejected,   ///< the update was not finite; nothing changed
};

/// ERLS over Np parameters. update() is real-time safe (fixed-size, no allocation).
template <int Np>
class Erls {
 public:
  using Vector = Eigen::Matrix<double, Np, 1>;
  using Matrix = Eigen::Matrix<double, Np, Np>;

  explicit Erls(const ErlsConfig& config = {}, const Vector& theta0 = Vector::Zero()) {
    configure(config, theta0);
  }

  /// Takes new settings and restarts from theta0 and P(0).
  void configure(const ErlsConfig& config, const Vector& theta0) {
    config_ = config;
    theta0_ = theta0;
    reset();
  }

  /// Takes new settings without losing the estimate; a new delta or theta0 takes effect at
  /// the next reset().
  void retune(const ErlsConfig& config, const Vector& theta0) {
    config_ = config;
    theta0_ = theta0;
  }

  /// Continues from `theta` with P(0) = I / delta, as from a fresh start; theta0 stays.
  void start_from(const Vector& theta) {
    theta_ = theta;
    P_ = Matrix::Identity() / config_.delta;
    last_error_ = 0.0;
  }

  /// Back to theta0 and P(0) = I / delta.
  void reset() {
    theta_ = theta0_;
    P_ = Matrix::Identity() / config_.delta;
    last_error_ = 0.0;
  }

  /// One update with regressor phi(n) and measurement y(n) (eq 7-11). Returns the result;
  /// prediction_error() is the a-priori error e(n) either way. Real-time safe.
  ErlsResult update(const Vector& phi, double y) {
    const double e = y - theta_.dot(phi);  // eq 9
    last_error_ = e;
    const Vector S = P_ * phi;             // eq 7
    const double q = phi.dot(S);
    Vector theta_new;
    Matrix P_new;
    if (config_.forgetting == Forgetting::exponential) {
      const Vector k = S / (config_.lambda + q);                       // eq 8
      theta_new = theta_ + k * e;                                      // eq 10
      P_new = (P_ - k * S.transpose()) / config_.lambda;               // eq 11, P symmetric
    } else {
      // Kulhavy (1987): information is discounted only along phi; eps may be negative
      // but 1 + eps q = lambda (1 + q) > 0 keeps P positive definite.
      const Vector k = S / (1.0 + q);
      theta_new = theta_ + k * e;
      const double eps = q > 1e-300 ? config_.lambda - (1.0 - config_.lambda) / q : 1.0;
      P_new = P_ - (S * S.transpose()) * (eps / (1.0 + eps * q));
    }
    P_new = 0.5 * (P_new + P_new.transpose());  // keep rounding from breaking symmetry
    const double trace = P_new.trace();
    const double trace_max = config_.trace_bound_factor * Np / config_.delta;
    if (trace > trace_max) P_new *= trace_max / trace;
    if (!theta_new.allFinite() || !P_new.allFinite()) return ErlsResult::rejected;
    theta_ = theta_new;
    P_ = P_new;
    return ErlsResult::updated;
  }

  [[nodiscard]] const Vector& theta() const { return theta_; }
  [[nodiscard]] const Matrix& covariance() const { return P_; }
  [[nodiscard]] double covariance_trace() const { return P_.trace(); }
  [[nodiscard]] double prediction_error() const { return last_error_; }
  [[nodiscard]] const ErlsConfig& config() const { return config_; }

 private:
  ErlsConfig config_;
  Vector theta0_ = Vector::Zero();
  Vector theta_ = Vector::Zero();
  Matrix P_ = Matrix::Identity();
  double last_error_ = 0.0;
};

}  // namespace selftune
