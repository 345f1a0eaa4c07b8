#pragma once
// Pole-placement PID, paper eq 15-22 as corrected in docs/algorithms.md section 6, generalized to
// an ARX model of order N by the Sylvester (Diophantine) solve.

#include <Eigen/Core>
#include <Eigen/LU>

#include <algorithm>
#include <array>
#include <cmath>
#include <complex>
#include <limits>
#include <optional>
#include <string>

#include "core/validation.hpp"

namespace selftune {

/// Where the reference enters the controller.
enum class ControllerForm {
  /// As in the paper: the whole controller acts on the error e = r - y.
  paper,
  /// Two degrees of freedom: the same S and G, the reference through T = D(1)/B(1), so the
  /// controller zeros act only on y and a step gives the designed response with no kick.
  two_dof,
};

struct PolePlacementConfig {
  static constexpr double kMinZeta = 0.1;
  static constexpr double kMinWn = 0.1;  ///< rad/s
  double zeta = 1.0;  ///< damping of the desired closed-loop pair, [0.1, 10]
  double wn = 2.0;    ///< natural frequency, rad/s, from 0.1 to below the Nyquist rate pi/Ts
  ControllerForm form = ControllerForm::paper;
  /// Where the closed loop's remaining 2N - 2 poles go (the observer polynomial
  /// Ao = (1 - p z^-1)^(2N-2), docs/algorithms.md section 6.1), in [0, kMaxObserverPole].
  /// 0 puts them at the origin, as the paper does: the fastest loop, and the largest gain at
  /// high frequency, which passes sensor noise to the motor. Towards 1 that gain falls and the
  /// loop rejects a disturbance more slowly; the reference response stays the designed one in
  /// the 2dof form (T = t0 Ao).
  double observer_pole = 0.0;
  static constexpr double kMaxObserverPole = 0.9;
  /// Reciprocal condition number (1-norm) of the Sylvester matrix below which a design is
  /// refused and the last good controller kept: it vanishes on a pole-zero cancellation.
  double min_rcond = 1e-9;
  /// Adds the friction-aware model's friction and offset estimates to the output
  /// (docs/algorithms.md section 9): f sat(e / hold_band) - u0. Needs estimator.friction_model
  /// and hold_band > 0.
  bool friction_compensation = false;
  /// > 0: the hold near the setpoint (section 9). Once the filtered error has stayed within
  /// this band, rad, for kHoldTime with the motor at rest, the law's integral action stops: it
  /// runs with the setpoint taken as the measurement, which keeps its proportional and
  /// derivative action about where the hold began. The hold ends when the filtered error leaves
  /// twice the band or moves by half the band, or the setpoint or mode changes. Static friction
  /// holds a motor at rest, and integrating a sub-band error against it is what makes the
  /// stick-slip cycle. Never while the PRBS runs. 0: off (the paper's law); else at least
  /// kMinHoldBand.
  double hold_band = 0.0;
  /// 0.1 mrad, about one count of a 16-bit encoder's turn: a narrower band makes the
  /// compensation's sat(e / hold_band) a sign function of the noise, which chatters.
  static constexpr double kMinHoldBand = 1e-4;
  static constexpr double kHoldTime = 0.5;         ///< s within the band before the hold
  static constexpr double kErrorFilterTime = 0.2;  ///< s, time constant of the filtered error
  /// At rest, for the hold: at the filtered speed the motor would travel less than this, or the
  /// band if narrower, over kHoldTime (rad). Not the band alone: a wide one would count a step's
  /// transient as rest.
  static constexpr double kRestTravel = 0.01;

  [[nodiscard]] std::optional<ValidationError> validate(double Ts, const std::string& prefix = "pole_placement.") const {
    // Lower bounds: zeta 0.1 already overshoots 73 %, and wn 0.1 rad/s settles in a minute;
    // below them (5e-324 was accepted) a design never settles and looks like a fault.
    if (auto e = detail::check_range(prefix + "zeta", zeta, kMinZeta, 10.0, true, true)) return e;
    if (auto e = detail::check_range(prefix + "wn", wn, kMinWn, M_PI / Ts, true, false)) {
      e->message += " (the Nyquist rate pi/Ts)";
      return e;
    }
    if (auto e = detail::check_range(prefix + "min_rcond", min_rcond, 0.0, 1e-2, true, true)) return e;
    if (auto e = detail::check_range(prefix + "observer_pole", observer_pole, 0.0, kMaxObserverPole, true, true)) {
      return e;
    }
    if (auto e = detail::check_range(prefix + "hold_band", hold_band, 0.0, 1.0, true, true)) return e;
    if (hold_band > 0.0 && hold_band < kMinHoldBand) {
      return ValidationError{prefix + "hold_band", prefix + "hold_band must be 0 (off) or at least 0.0001 rad, not " +
                                                       detail::format_value(hold_band)};
    }
    if (friction_compensation && !(hold_band > 0.0)) {
      return ValidationError{prefix + "friction_compensation",
                             prefix + "friction_compensation needs " + prefix +
                                 "hold_band > 0: the band is where the compensation fades out"};
    }
    return std::nullopt;
  }
};

/// Desired closed-loop polynomial D(z^-1) = 1 + d1 z^-1 + d2 z^-2, eq 20, with the
/// overdamped case (zeta > 1) through cosh. The z-plane image of s^2 + 2 zeta wn s + wn^2.
inline std::array<double, 2> desired_polynomial(double zeta, double wn, double Ts) {
  const double decay = std::exp(-zeta * wn * Ts);
  double c;
  if (zeta < 1.0) {
    c = std::cos(wn * Ts * std::sqrt(1.0 - zeta * zeta));
  } else {
    c = std::cosh(wn * Ts * std::sqrt(zeta * zeta - 1.0));
  }
  return {-2.0 * decay * c, decay * decay};
}

/// Controller of eq 15 for order N: G(z^-1) / ((1 - z^-1) F(z^-1)) with
/// G = beta0 + ... + betaN z^-N and F = 1 + alpha1 z^-1 + ... + alpha(N-1) z^-(N-1).
/// For N = 2 these are the paper's beta0, beta1, beta2 and alpha.
template <int N>
struct ControllerCoefficients {
  std::array<double, N + 1> beta{};
  std::array<double, N - 1> alpha{};
  double T = 0.0;  ///< reference gain at rest of the two-degree-of-freedom form, D(1) Ao(1) / B(1) = G(1)
  /// The two-degree-of-freedom form's reference filter T(z^-1) = t0 Ao(z^-1), t0 = D(1)/B(1):
  /// the observer poles cancel from r to y. {T, 0, ..} with the observer at the origin.
  std::array<double, 2 * N - 1> t{};
};

template <int N>
struct DesignResult {
  ControllerCoefficients<N> controller;
  double rcond = 0.0;  ///< reciprocal 1-norm condition number of the Sylvester matrix
  bool ok = false;     ///< finite and rcond >= min_rcond
};

/// Ao(z^-1) = (1 - p z^-1)^(2N-2) as its coefficients 1, ao1 .. ao(2N-2).
template <int N>
std::array<double, 2 * N - 1> observer_polynomial(double p) {
  std::array<double, 2 * N - 1> ao{};
  ao[0] = 1.0;
  for (int power = 1; power <= 2 * N - 2; ++power) {
    for (int k = power; k >= 1; --k) ao[k] -= p * ao[k - 1];
  }
  return ao;
}

/// Solves A(z^-1)(1 - z^-1)F(z^-1) + B(z^-1)G(z^-1) = D(z^-1) Ao(z^-1) for F and G, where
/// A = 1 + a1 z^-1 + ... + aN z^-N, B = b1 z^-1 + ... + bN z^-N, D = 1 + d1 z^-1 + d2 z^-2 and
/// Ao = (1 - p z^-1)^(2N-2) the remaining closed-loop poles at `observer_pole` p (the paper: 0,
/// at the origin). For N = 2, p = 0 this is the corrected eq 21.
/// Real-time safe: fixed-size matrices, explicit inverse (cofactors for N = 2).
template <int N>
DesignResult<N> design_pole_placement(const std::array<double, N>& a, const std::array<double, N>& b,
                                      const std::array<double, 2>& d, double min_rcond, double observer_pole = 0.0) {
  constexpr int M = 2 * N;
  const std::array<double, 2 * N - 1> ao = observer_polynomial<N>(observer_pole);
  // The closed loop's polynomial D Ao, z^0 .. z^-M.
  std::array<double, M + 1> closed_loop{};
  const std::array<double, 3> dd = {1.0, d[0], d[1]};
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 2 * N - 1; ++j) closed_loop[i + j] += dd[i] * ao[j];
  }
  // A'(z^-1) = A (1 - z^-1): a'_0 = 1, a'_k = a_k - a_(k-1), a'_(N+1) = -a_N.
  std::array<double, N + 2> ap{};
  ap[0] = 1.0;
  for (int k = 1; k <= N + 1; ++k) {
    const double ak = k <= N ? a[k - 1] : 0.0;
    const double akm1 = k == 1 ? 1.0 : a[k - 2];
    ap[k] = ak - akm1;
  }
  // Unknowns x = [g0 .. gN, f1 .. f(N-1)]; row k-1 is the z^-k coefficient, k = 1..2N.
  Eigen::Matrix<double, M, M> S = Eigen::Matrix<double, M, M>::Zero();
  Eigen::Matrix<double, M, 1> rhs;
  for (int k = 1; k <= M; ++k) {
    for (int i = 0; i <= N; ++i) {
      const int j = k - i;  // B's coefficient index
      if (j >= 1 && j <= N) S(k - 1, i) = b[j - 1];
    }
    for (int f = 1; f <= N - 1; ++f) {
      const int j = k - f;  // A' coefficient index
      if (j >= 0 && j <= N + 1) S(k - 1, N + f) = ap[j];
    }
    const double apk = k <= N + 1 ? ap[k] : 0.0;
    rhs(k - 1) = closed_loop[k] - apk;
  }

  DesignResult<N> result;
  Eigen::Matrix<double, M, M> inverse;
  if constexpr (M <= 4) {
    bool invertible = false;
    double determinant = 0.0;
    S.computeInverseAndDetWithCheck(inverse, determinant, invertible, 0.0);
    if (!invertible) return result;
  } else {
    const Eigen::PartialPivLU<Eigen::Matrix<double, M, M>> lu(S);
    inverse = lu.inverse();
  }
  const double norm = S.cwiseAbs().colwise().sum().maxCoeff();
  const double inverse_norm = inverse.cwiseAbs().colwise().sum().maxCoeff();
  result.rcond = 1.0 / (norm * inverse_norm);
  if (!std::isfinite(result.rcond)) result.rcond = 0.0;
  const Eigen::Matrix<double, M, 1> x = inverse * rhs;

  double b_sum = 0.0;
  for (double bi : b) b_sum += bi;
  for (int i = 0; i <= N; ++i) result.controller.beta[i] = x(i);
  for (int f = 1; f <= N - 1; ++f) result.controller.alpha[f - 1] = x(N + f);
  const double t0 = (1.0 + d[0] + d[1]) / b_sum;
  double ao_sum = 0.0;
  for (int k = 0; k < 2 * N - 1; ++k) {
    result.controller.t[k] = t0 * ao[k];
    ao_sum += ao[k];
  }
  result.controller.T = observer_pole == 0.0 ? t0 : t0 * ao_sum;
  result.ok = x.allFinite() && std::isfinite(result.controller.T) && result.rcond >= min_rcond;
  return result;
}

/// True when every root of c[0] + c[1] z^-1 + .. + c[K-1] z^-(K-1) (c[0] != 0) lies strictly
/// inside |z| < radius: the Schur-Cohn (Jury) reduction on the polynomial scaled by the radius.
/// Real-time safe: fixed-size, no root finding.
template <std::size_t K>
bool roots_inside(std::array<double, K> c, double radius) {
  double scale = 1.0;
  for (std::size_t k = 1; k < K; ++k) {
    scale /= radius;
    c[k] *= scale;  // roots of p(radius w) inside the unit circle
  }
  for (std::size_t n = K - 1; n > 0; --n) {
    if (!(c[0] != 0.0) || !std::isfinite(c[n])) return false;
    const double reflection = c[n] / c[0];
    if (!(std::abs(reflection) < 1.0)) return false;
    std::array<double, K> next{};
    for (std::size_t j = 0; j < n; ++j) next[j] = c[j] - reflection * c[n - j];
    c = next;
  }
  return true;
}

/// The overshoot of the designed loop's unit step, as a fraction of the step: the ARX model
/// a = [a1 .. aN], b = [b1 .. bN] under `controller` in `form`, from rest, over `samples`
/// samples (the controller's zeros included: the paper form's kick on the error's jump
/// overshoots 79 % at zeta 0.5 and Ts 0.1 s where the poles alone say 16 %). 0 when it never
/// passes the step; infinity when the response diverges. No allocation.
template <int N>
double designed_step_response(const std::array<double, N>& a, const std::array<double, N>& b,
                              const ControllerCoefficients<N>& controller, ControllerForm form, int samples,
                              double* response);

template <int N>
double designed_step_overshoot(const std::array<double, N>& a, const std::array<double, N>& b,
                               const ControllerCoefficients<N>& controller, ControllerForm form, int samples) {
  return designed_step_response<N>(a, b, controller, form, samples, nullptr);
}

/// The same simulation, writing y of each sample to `response` (when not null, `samples`
/// long) for a unit step: what the design promises, to draw beside a measured step. After a
/// divergence the rest of `response` is NaN.
template <int N>
double designed_step_response(const std::array<double, N>& a, const std::array<double, N>& b,
                              const ControllerCoefficients<N>& controller, ControllerForm form, int samples,
                              double* response) {
  // (1 - z^-1) F(z^-1) = 1 + s1 z^-1 + .. + sN z^-N, F = 1 + alpha1 z^-1 + ..
  std::array<double, N> s{};
  for (int k = 1; k <= N; ++k) {
    const double fk = k <= N - 1 ? controller.alpha[k - 1] : 0.0;
    const double fkm1 = k == 1 ? 1.0 : controller.alpha[k - 2];
    s[k - 1] = fk - fkm1;
  }
  bool filtered = false;
  for (int k = 1; k < 2 * N - 1; ++k) filtered = filtered || controller.t[k] != 0.0;
  std::array<double, N> y_past{}, u_past{}, e_past{};  // newest first; all 0 at rest before the step
  double peak = 0.0;
  for (int n = 0; n < samples; ++n) {
    double y = 0.0;
    for (int k = 0; k < N; ++k) y += -a[k] * y_past[k] + b[k] * u_past[k];
    if (!(std::abs(y) < 1e6)) {
      if (response != nullptr) std::fill(response + n, response + samples, std::numeric_limits<double>::quiet_NaN());
      return std::numeric_limits<double>::infinity();
    }
    if (response != nullptr) response[n] = y;
    peak = std::max(peak, y);
    const double e = 1.0 - y;
    double u = 0.0;
    for (int k = 0; k < N; ++k) u -= s[k] * u_past[k];
    if (form == ControllerForm::paper) {
      u += controller.beta[0] * e;
      for (int k = 1; k <= N; ++k) u += controller.beta[k] * e_past[k - 1];
    } else {
      // T(z^-1) r with r = 1 from n = 0: the sum of the filter's taps that have seen the step.
      double reference = filtered ? 0.0 : controller.T;
      if (filtered) {
        for (int k = 0; k < 2 * N - 1 && k <= n; ++k) reference += controller.t[k];
      }
      u += reference - controller.beta[0] * y;
      for (int k = 1; k <= N; ++k) u -= controller.beta[k] * y_past[k - 1];
    }
    for (int k = N - 1; k > 0; --k) {
      y_past[k] = y_past[k - 1];
      u_past[k] = u_past[k - 1];
      e_past[k] = e_past[k - 1];
    }
    y_past[0] = y;
    u_past[0] = u;
    e_past[0] = e;
  }
  return std::max(0.0, peak - 1.0);
}

/// Closed-form eq 22 for N = 2 with the sign of r corrected; an independent check of the
/// matrix solve. Returns {beta0, beta1, beta2, alpha}.
inline std::array<double, 4> design_pole_placement_closed_form(double a1, double a2, double b1, double b2,
                                                               double d1, double d2) {
  const double s = a2 * ((b1 + b2) * (a1 * b2 - a2 * b1) + b2 * (b1 * d2 - b2 * d1 - b2));
  const double r = (b1 + b2) * (a2 * b1 * b1 - a1 * b1 * b2 + b2 * b2);
  const double beta2 = -s / r;
  const double alpha = beta2 * b2 / a2;
  const double beta0 = (d1 + 1.0 - a1 - alpha) / b1;
  const double beta1 = a2 / b2 - beta2 * (b1 / b2 - a1 / a2 + 1.0);
  return {beta0, beta1, beta2, alpha};
}

}  // namespace selftune
