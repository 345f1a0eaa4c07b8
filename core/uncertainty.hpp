#pragma once
// The standard deviation of a recursive estimate under exponential forgetting
// (docs/algorithms.md section 3.2).

#include <Eigen/Core>

#include <cmath>
#include <limits>

namespace selftune {

/// With exponential forgetting the estimate's error is theta_n - theta = P_n sum_k
/// lambda^(n-k) zeta_k w_k (zeta = phi for ERLS), so for a white equation error w of variance
/// sigma^2: Cov = sigma^2 P M P', M = sum_k lambda^(2(n-k)) zeta_k zeta_k'. Once the start has
/// been forgotten that is sigma^2 P / (1 + lambda) for ERLS, and sigma^2 P with lambda = 1.
/// sigma^2 is the average of the squared a-priori errors, weighted with the same forgetting and
/// each divided by the excess the parameter error adds to it, 1 + phi' P zeta / lambda (the
/// recursive residuals of least squares). Real-time safe.
template <int Np>
class EstimateSpread {
 public:
  using Vector = Eigen::Matrix<double, Np, 1>;
  using Matrix = Eigen::Matrix<double, Np, Np>;

  /// No data: the deviation is unknown (NaN) until the first add().
  void reset() {
    M_.setZero();
    weighted_squares_ = 0.0;
    weight_ = 0.0;
    updates_ = 0;
  }

  /// A committed update with instrument zeta, a-priori error e and denominator
  /// lambda + phi' P zeta (P before the update).
  void add(const Vector& zeta, double e, double denominator, double lambda) {
    // An IV denominator below lambda (phi' P zeta < 0) is no variance excess: e^2 as it is.
    const double scale = denominator > lambda ? lambda / denominator : 1.0;
    weighted_squares_ = lambda * weighted_squares_ + e * e * scale;
    weight_ = lambda * weight_ + 1.0;
    M_ = (lambda * lambda) * M_ + zeta * zeta.transpose();
    if (updates_ < std::numeric_limits<int>::max()) ++updates_;
  }

  /// add()s since reset().
  [[nodiscard]] int updates() const { return updates_; }

  /// sigma^2, NaN before any data.
  [[nodiscard]] double residual_variance() const {
    return weight_ > 0.0 ? weighted_squares_ / weight_ : std::numeric_limits<double>::quiet_NaN();
  }

  /// sigma^2 P M P' for the estimator's current P: symmetric, NaN before any data.
  [[nodiscard]] Matrix covariance(const Matrix& P) const { return residual_variance() * (P * M_ * P.transpose()); }

  /// sqrt(diag(covariance(P))).
  [[nodiscard]] Vector deviation(const Matrix& P) const { return covariance(P).diagonal().cwiseSqrt(); }

 private:
  Matrix M_ = Matrix::Zero();
  double weighted_squares_ = 0.0;
  double weight_ = 0.0;
  int updates_ = 0;
};

}  // namespace selftune
