#pragma once
// Recursive instrumental variables with forgetting, and the instrument it needs in closed loop
// (docs/algorithms.md section 3.1): an ARX estimate without least squares' bias under sensor noise.

#include <Eigen/Core>

#include <algorithm>
#include <array>
#include <cmath>

#include "core/erls.hpp"
#include "core/pd.hpp"

namespace selftune {

/// theta += k e, k = P zeta / (lambda + phi' P zeta), P = (P - k phi' P) / lambda: the
/// exponentially weighted solution of sum lambda^(n-k) zeta(k) (y(k) - phi(k)' theta) = 0 from
/// theta0 and P(0) = I / delta. With zeta = phi it is ERLS. Guards as ERLS's: the trace bound and
/// no non-finite commit; and since this P is not positive definite, an instrument almost
/// orthogonal to the regressor (lambda + phi' P zeta below lambda / 2) is rejected rather than
/// divided by. update() is real-time safe.
template <int Np>
class RecursiveIv {
 public:
  using Vector = Eigen::Matrix<double, Np, 1>;
  using Matrix = Eigen::Matrix<double, Np, Np>;

  /// Takes new settings (forgetting must be exponential); a new delta takes effect at reset().
  void retune(const ErlsConfig& config) { config_ = config; }

  /// Back to theta and P(0) = I / delta.
  void reset(const Vector& theta) {
    theta_ = theta;
    P_ = Matrix::Identity() / config_.delta;
    last_error_ = 0.0;
    last_denominator_ = config_.lambda;
  }

  /// One update with regressor phi(n), instrument zeta(n) and measurement y(n). Real-time safe.
  ErlsResult update(const Vector& phi, const Vector& zeta, double y) {
    const double e = y - theta_.dot(phi);
    last_error_ = e;
    const Vector S = P_ * zeta;
    const double denominator = config_.lambda + phi.dot(S);
    last_denominator_ = denominator;
    if (!(denominator >= 0.5 * config_.lambda)) return ErlsResult::rejected;
    const Vector k = S / denominator;
    const Vector theta_new = theta_ + k * e;
    Matrix P_new = (P_ - k * (P_.transpose() * phi).transpose()) / config_.lambda;
    const double trace = P_new.trace();
    const double trace_max = config_.trace_bound_factor * Np / config_.delta;
    if (trace > trace_max) P_new *= trace_max / trace;
    if (!theta_new.allFinite() || !P_new.allFinite()) return ErlsResult::rejected;
    theta_ = theta_new;
    P_ = P_new;
    return ErlsResult::updated;
  }

  [[nodiscard]] const Vector& theta() const { return theta_; }
  [[nodiscard]] const Matrix& covariance() const { return P_; }  ///< P; not symmetric
  [[nodiscard]] double prediction_error() const { return last_error_; }
  /// lambda + phi' P zeta of the last update, for the residual's scaling (section 3.2).
  [[nodiscard]] double last_denominator() const { return last_denominator_; }

 private:
  ErlsConfig config_;
  Vector theta_ = Vector::Zero();
  Matrix P_ = Matrix::Identity();
  double last_error_ = 0.0;
  double last_denominator_ = 1.0;
};

/// The data of the iv method for order N (section 3.1): y and u through the prefilter
/// L = 1 / (1 - c z^-1)^2, and the instrument: the same regressor built from an auxiliary closed
/// loop, the model theta_aux under the PD, driven by the setpoint and the PRBS only, so it
/// carries none of the sensor noise that feedback puts into u:
///   x(n) = theta_aux' [-x(n-1) .. -x(n-N), ux(n-1) .. ux(n-N)],
///   ux(n) = sat(PD(r(n) - x(n)) + prbs(n)),   zeta(n) = L [-x(n-1) .., ux(n-1) ..].
/// Real-time safe.
template <int N>
class IvInstrument {
 public:
  using Vector = Eigen::Matrix<double, 2 * N, 1>;

  /// `pole` is c in [0, 1); `pd` and `voltage_limit` are the auxiliary loop's.
  void configure(double pole, const PdConfig& pd, double voltage_limit) {
    c_ = pole;
    pd_.set_config(pd);
    voltage_limit_ = voltage_limit;
  }

  /// Sample n, every sample: y(n) (finite) and u(n-1) through the prefilter.
  void filter(double y, double u_previous) {
    shift_filtered(yf_, y);
    shift_filtered(uf_, u_previous);
  }

  /// Starts the auxiliary loop at sample n from the measured signals, as if it had always
  /// followed them: x(n-k) = y(n-k), ux(n-k) = u(n-k) and their filtered histories, and the PD
  /// continuing from u(n-1) - prbs(n-1) (it produced that) at the error r(n-1) - y(n-1).
  /// `phi` is the raw regressor phi(n). Call after filter().
  void start(const Vector& phi, double r_previous, double prbs_previous) {
    for (int k = 0; k < N; ++k) {
      x_[k] = -phi(k);
      ux_[k] = phi(N + k);
      xf_[k] = yf_[k + 1];
      uxf_[k] = uf_[k];
    }
    err_previous_ = r_previous - x_[0];
    pd_.track(ux_[0] - prbs_previous, err_previous_);
  }

  /// End of sample n: x(n) from the auxiliary model, then ux(n) from r(n) and prbs(n).
  /// Returns x(n); the caller restarts the loop if it strays.
  double advance(const Vector& theta_aux, double r, double prbs) {
    double x = 0.0;
    for (int k = 0; k < N; ++k) x += -theta_aux(k) * x_[k] + theta_aux(N + k) * ux_[k];
    const double err = r - x;
    double ux = pd_.step(err, err_previous_) + prbs;
    ux = std::isfinite(ux) ? std::clamp(ux, -voltage_limit_, voltage_limit_) : 0.0;
    err_previous_ = err;
    shift(x_, x);
    shift(ux_, ux);
    shift_filtered(xf_, x);
    shift_filtered(uxf_, ux);
    return x;
  }

  /// phi_f(n) = [-y_f(n-1) .., u_f(n-1) ..] and y_f(n).
  [[nodiscard]] Vector regressor() const {
    Vector phi;
    for (int k = 0; k < N; ++k) {
      phi(k) = -yf_[k + 1];
      phi(N + k) = uf_[k];
    }
    return phi;
  }
  [[nodiscard]] double output() const { return yf_[0]; }
  /// ux(n-1) - ux(n-2), the instrument's input increment.
  [[nodiscard]] double input_increment() const { return ux_[0] - ux_[1]; }
  /// zeta(n) = [-x_f(n-1) .., ux_f(n-1) ..].
  [[nodiscard]] Vector instrument() const {
    Vector zeta;
    for (int k = 0; k < N; ++k) {
      zeta(k) = -xf_[k];
      zeta(N + k) = uxf_[k];
    }
    return zeta;
  }

 private:
  template <std::size_t M>
  static void shift(std::array<double, M>& past, double newest) {
    for (std::size_t k = M - 1; k > 0; --k) past[k] = past[k - 1];
    past[0] = newest;
  }
  /// f(n) = v(n) + 2 c f(n-1) - c^2 f(n-2) into the history f(n), f(n-1), ...
  template <std::size_t M>
  void shift_filtered(std::array<double, M>& f, double v) const {
    shift(f, v + 2.0 * c_ * f[0] - c_ * c_ * f[1]);
  }

  double c_ = 0.0;
  DigitalPd pd_;
  double voltage_limit_ = 10.0;
  double err_previous_ = 0.0;
  std::array<double, N> x_{};       ///< x(n-1) .. x(n-N)
  std::array<double, N> ux_{};      ///< ux(n-1) ..
  std::array<double, N + 1> yf_{};  ///< y_f(n) .. y_f(n-N)
  std::array<double, N> uf_{};      ///< u_f(n-1) .. u_f(n-N)
  std::array<double, N> xf_{};      ///< x_f(n-1) .. x_f(n-N)
  std::array<double, N> uxf_{};     ///< ux_f(n-1) .. ux_f(n-N)
};

}  // namespace selftune
