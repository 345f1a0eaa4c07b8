#pragma once
// The friction-aware ARX model (docs/algorithms.md section 9): the ARX regressor extended by the
// sign of the measured speed and, optionally, a constant, estimated by the same ERLS.

#include <Eigen/Core>

#include <array>
#include <cmath>

#include "core/erls.hpp"
#include "core/uncertainty.hpp"

namespace selftune {

/// ERLS over [a1 .. aN, b1 .. bN, c] (Extra = 1) or [.., c, d] (Extra = 2), with
/// phi = [-y(n-1) .., u(n-1) .., sign(v(n-1)), 1]. Real-time safe.
template <int N, int Extra>
class FrictionArx {
 public:
  static constexpr int kLinear = 2 * N;
  static constexpr int kParams = kLinear + Extra;
  using Linear = Eigen::Matrix<double, kLinear, 1>;
  using Vector = Eigen::Matrix<double, kParams, 1>;

  void configure(const ErlsConfig& config, const Linear& theta0) {
    erls_.configure(config, extended(theta0));
    spread_.reset();
  }
  void retune(const ErlsConfig& config, const Linear& theta0) { erls_.retune(config, extended(theta0)); }
  /// Continues from a linear estimate, friction and offset 0, with P(0).
  void start_from(const Linear& theta) {
    erls_.start_from(extended(theta));
    spread_.reset();
  }
  void reset() {
    erls_.reset();
    spread_.reset();
  }

  ErlsResult update(const Linear& phi, double motion_sign, double y) {
    Vector phi_ext;
    phi_ext.template head<kLinear>() = phi;
    phi_ext(kLinear) = motion_sign;
    if constexpr (Extra == 2) phi_ext(kLinear + 1) = 1.0;
    const double q = phi_ext.dot(erls_.covariance() * phi_ext);
    const double lambda = erls_.config().lambda;
    const ErlsResult result = erls_.update(phi_ext, y);
    if (result == ErlsResult::updated) spread_.add(phi_ext, erls_.prediction_error(), lambda + q, lambda);
    return result;
  }

  [[nodiscard]] Linear linear() const { return erls_.theta().template head<kLinear>(); }
  [[nodiscard]] Linear linear_std() const { return spread_.deviation(erls_.covariance()).template head<kLinear>(); }
  /// The covariance of the linear part (the friction terms' own rows and columns left out).
  [[nodiscard]] Eigen::Matrix<double, kLinear, kLinear> linear_covariance() const {
    return spread_.covariance(erls_.covariance()).template topLeftCorner<kLinear, kLinear>();
  }
  [[nodiscard]] double covariance_trace() const { return erls_.covariance_trace(); }
  [[nodiscard]] int spread_updates() const { return spread_.updates(); }
  [[nodiscard]] double prediction_error() const { return erls_.prediction_error(); }

  /// Coulomb friction f and offset u0 as volts of input, from c sign(v) + d = B(1) (u0 - f sign(v)):
  /// friction held over the sample enters like the input it opposes. Both 0 while B(1) is 0 or
  /// the result is not finite.
  [[nodiscard]] std::array<double, 2> volts() const {
    const Vector& t = erls_.theta();
    const double gain = t.template segment<N>(N).sum();
    const double f = -t(kLinear) / gain;
    const double u0 = Extra == 2 ? t(kParams - 1) / gain : 0.0;
    if (!(gain != 0.0) || !std::isfinite(f) || !std::isfinite(u0)) return {0.0, 0.0};
    return {f, u0};
  }

 private:
  static Vector extended(const Linear& theta) {
    Vector v = Vector::Zero();
    v.template head<kLinear>() = theta;
    return v;
  }

  Erls<kParams> erls_;
  EstimateSpread<kParams> spread_;
};

}  // namespace selftune
