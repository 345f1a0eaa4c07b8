#pragma once
// Robust stability of a pole-placement controller against the uncertainty of the estimate it
// was designed from (docs/algorithms.md section 8.1).

#include <Eigen/Core>

#include <algorithm>
#include <array>
#include <cmath>
#include <complex>
#include <limits>

#include "core/pole_placement.hpp"

namespace selftune {

/// The frequencies the robustness ratio is evaluated at, rad/sample: 0, pi, the desired pair's
/// damped frequency and kLogPoints log-spaced from kLowest (or a tenth of wn Ts, if lower) to pi.
/// |Acl| is smallest near the closed-loop poles' angles, which for a slow design lie decades
/// below pi: the log spacing resolves them at any sample time (about 18 % apart), and the damped
/// frequency itself is on the grid for lightly damped pairs. The powers z^-k = e^(-j k omega)
/// are computed here, once per setting, so that the ratio needs no trigonometry.
struct RobustnessGrid {
  static constexpr int kLogPoints = 64;
  static constexpr int kPoints = kLogPoints + 3;
  static constexpr double kLowest = 1e-2;
  static constexpr int kMaxPower = 6;  ///< 2N for order 3
  std::array<double, kPoints> omega{};
  std::array<std::array<std::complex<double>, kMaxPower + 1>, kPoints> powers{};

  RobustnessGrid() { set_powers(); }
  RobustnessGrid(double zeta, double wn, double Ts) {
    const double wn_ts = wn * Ts;
    const double lowest = std::min(kLowest, 0.1 * wn_ts);
    const double ratio = std::log(M_PI / lowest) / (kLogPoints - 1);
    for (int k = 0; k < kLogPoints; ++k) omega[k] = lowest * std::exp(ratio * k);
    omega[kLogPoints] = 0.0;
    omega[kLogPoints + 1] = M_PI;
    omega[kLogPoints + 2] = zeta < 1.0 ? wn_ts * std::sqrt(1.0 - zeta * zeta) : 0.0;
    set_powers();
  }

  /// After omega changed.
  void set_powers() {
    for (int i = 0; i < kPoints; ++i) {
      for (int k = 0; k <= kMaxPower; ++k) powers[i][k] = std::polar(1.0, -k * omega[i]);
    }
  }
};

/// For the controller c with R = (1 - z^-1) F and G, the estimate theta = [a1 .. aN, b1 .. bN]
/// and its covariance `covariance`: max over the grid of
///   kappa sqrt(J C J^H) / |Acl|,   Acl = A R + B G,   J = [z^-k R (k = 1..N), z^-k G (k = 1..N)],
/// at z = e^(j omega). A plant theta + d changes the closed loop's polynomial by J d, and for
/// every d in the ellipsoid d' C^-1 d <= kappa^2, |J d| <= kappa sqrt(J C J^H). So below 1, and
/// with Acl's roots inside the unit circle, |J d| < |Acl| on the whole circle and by Rouche's
/// theorem every plant of that ellipsoid is stabilized too: the design is robust to kappa
/// standard deviations of the estimate. Infinity when Acl has a root on or outside the unit
/// circle (the controller does not stabilize the estimate itself) or a value is not finite.
/// Real-time safe: fixed-size, no allocation.
template <int N>
double robustness_ratio(const ControllerCoefficients<N>& c, const Eigen::Matrix<double, 2 * N, 1>& theta,
                        const Eigen::Matrix<double, 2 * N, 2 * N>& covariance, double kappa,
                        const RobustnessGrid& grid) {
  constexpr double kInfinity = std::numeric_limits<double>::infinity();
  // R = (1 - z^-1)(1 + alpha1 z^-1 + ..), degree N; G = beta0 + .. + betaN z^-N.
  std::array<double, N + 1> r{};
  r[0] = 1.0;
  for (int k = 1; k <= N; ++k) {
    const double fk = k <= N - 1 ? c.alpha[k - 1] : 0.0;
    const double fkm1 = k == 1 ? 1.0 : c.alpha[k - 2];
    r[k] = fk - fkm1;
  }
  // The closed loop's polynomial A R + B G, z^0 .. z^-2N.
  std::array<double, 2 * N + 1> closed_loop{};
  for (int i = 0; i <= N; ++i) {
    const double ai = i == 0 ? 1.0 : theta(i - 1);
    for (int j = 0; j <= N; ++j) closed_loop[i + j] += ai * r[j];
  }
  for (int i = 1; i <= N; ++i) {
    for (int j = 0; j <= N; ++j) closed_loop[i + j] += theta(N + i - 1) * c.beta[j];
  }
  if (!roots_inside(closed_loop, 1.0) || !covariance.allFinite()) return kInfinity;

  using Complex = std::complex<double>;
  static_assert(2 * N <= RobustnessGrid::kMaxPower);
  // J C J^H = |R|^2 p Caa p^H + |G|^2 p Cbb p^H + 2 Re(R conj(G) p Cab p^H), p = [z^-1 .. z^-N],
  // and p C p^H = sum over m of (the sum of C's m-th diagonal) z^-m: those sums once per call.
  std::array<double, 2 * N - 1> caa{}, cbb{}, cab{};  // index m + N - 1, m = k - l in -(N-1) .. N-1
  for (int k = 0; k < N; ++k) {
    for (int l = 0; l < N; ++l) {
      caa[k - l + N - 1] += covariance(k, l);
      cbb[k - l + N - 1] += covariance(N + k, N + l);
      cab[k - l + N - 1] += covariance(k, N + l);
    }
  }
  auto diagonal_sum = [](const std::array<double, 2 * N - 1>& sums, const auto& power) {
    Complex sum = sums[N - 1];
    for (int m = 1; m < N; ++m) sum += sums[N - 1 + m] * power[m] + sums[N - 1 - m] * std::conj(power[m]);
    return sum;
  };
  double worst = 0.0;  // of variance / |Acl|^2
  for (const auto& power : grid.powers) {
    Complex rz = 0.0, gz = 0.0, acl = 0.0;
    for (int k = 0; k <= N; ++k) {
      rz += r[k] * power[k];
      gz += c.beta[k] * power[k];
    }
    for (int k = 0; k <= 2 * N; ++k) acl += closed_loop[k] * power[k];
    const double variance = std::norm(rz) * diagonal_sum(caa, power).real() +
                            std::norm(gz) * diagonal_sum(cbb, power).real() +
                            2.0 * (rz * std::conj(gz) * diagonal_sum(cab, power)).real();
    worst = std::max(worst, std::max(variance, 0.0) / std::norm(acl));
  }
  worst = kappa * std::sqrt(worst);
  if (!std::isfinite(worst)) return kInfinity;
  return worst;
}

}  // namespace selftune
