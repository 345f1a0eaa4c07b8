// The robustness ratio (core/robustness.hpp) against independent references: the perturbed
// closed loops' roots from the companion matrix (core/polynomial.hpp), a dense frequency
// sweep, and the exact destabilizing perturbation along one direction found by bisection.

#include <doctest/doctest.h>

#include <Eigen/Cholesky>

#include <cmath>
#include <random>
#include <vector>

#include "core/polynomial.hpp"
#include "core/pole_placement.hpp"
#include "core/robustness.hpp"

using namespace selftune;

namespace {

using Vector4 = Eigen::Matrix<double, 4, 1>;
using Matrix4 = Eigen::Matrix<double, 4, 4>;

// The exact ZOH model of the default motor at Ts 0.05 s.
const Vector4 kTheta = (Vector4() << -1.80563537652512, 0.80563537652512, 0.04475349765659821, 0.04303630589213116).finished();

ControllerCoefficients<2> design(const Vector4& theta, double zeta, double wn, double Ts, double observer = 0.0) {
  const auto d = desired_polynomial(zeta, wn, Ts);
  const DesignResult<2> r = design_pole_placement<2>({theta(0), theta(1)}, {theta(2), theta(3)}, d, 0.0, observer);
  REQUIRE(r.ok);
  return r.controller;
}

/// The largest |root| of the closed loop of plant theta with controller c, from the
/// companion matrix: A (1 - z^-1) F + B G.
double spectral_radius(const Vector4& theta, const ControllerCoefficients<2>& c) {
  const std::vector<double> A = {1.0, theta(0), theta(1)}, B = {0.0, theta(2), theta(3)};
  const std::vector<double> F = {1.0, c.alpha[0]}, G = {c.beta[0], c.beta[1], c.beta[2]};
  const std::vector<double> poly = poly_add(poly_multiply(poly_multiply(A, {1.0, -1.0}), F), poly_multiply(B, G));
  double radius = 0.0;
  for (const auto& z : poly_roots_z(poly)) radius = std::max(radius, std::abs(z));
  return radius;
}

/// A random symmetric positive definite covariance with correlated parameters.
Matrix4 random_covariance(std::mt19937& rng) {
  std::normal_distribution<double> g(0.0, 1.0);
  Matrix4 L = Matrix4::Zero();
  for (int i = 0; i < 4; ++i) {
    for (int j = 0; j <= i; ++j) L(i, j) = g(rng);
  }
  const Vector4 scale = (Vector4() << 1.0, 1.0, 0.05, 0.05).finished();  // b is ~20 times smaller than a
  return scale.asDiagonal() * (L * L.transpose() + 0.05 * Matrix4::Identity()) * scale.asDiagonal();
}

/// The ratio over 200001 equally spaced frequencies, RobustnessGrid::kPoints at a time.
double dense_ratio(const ControllerCoefficients<2>& c, const Vector4& theta, const Matrix4& covariance) {
  constexpr int kDense = 200000;
  RobustnessGrid chunk;
  double worst = 0.0;
  for (int start = 0; start <= kDense; start += RobustnessGrid::kPoints) {
    for (int j = 0; j < RobustnessGrid::kPoints; ++j) chunk.omega[j] = M_PI * std::min(start + j, kDense) / kDense;
    chunk.set_powers();
    worst = std::max(worst, robustness_ratio<2>(c, theta, covariance, 1.0, chunk));
  }
  return worst;
}

}  // namespace

TEST_CASE("robustness ratio: below 1, every plant on the ellipsoid's boundary is stabilized (companion-matrix roots)") {
  std::mt19937 rng(7);
  std::normal_distribution<double> g(0.0, 1.0);
  const RobustnessGrid grid(0.9, 4.0, 0.05);
  const ControllerCoefficients<2> c = design(kTheta, 0.9, 4.0, 0.05);
  int unstable_beyond = 0;
  for (int trial = 0; trial < 20; ++trial) {
    Matrix4 C = random_covariance(rng);
    // Scale the covariance so that the ratio is 0.95: the bound nearly binding.
    const double ratio = robustness_ratio<2>(c, kTheta, C, 1.0, grid);
    REQUIRE(std::isfinite(ratio));
    C *= std::pow(0.95 / ratio, 2);
    CHECK(robustness_ratio<2>(c, kTheta, C, 1.0, grid) == doctest::Approx(0.95).epsilon(1e-9));
    const Matrix4 L = C.llt().matrixL();
    double largest = 0.0;
    for (int k = 0; k < 300; ++k) {
      Vector4 u;
      for (int i = 0; i < 4; ++i) u(i) = g(rng);
      const Vector4 d = L * (u / u.norm());  // on the boundary d' C^-1 d = 1
      largest = std::max(largest, spectral_radius(kTheta + d, c));
      // Far beyond the bound some plants are not stabilized: the bound is not vacuous.
      if (spectral_radius(kTheta + 30.0 * d, c) >= 1.0) ++unstable_beyond;
    }
    CAPTURE(trial);
    CHECK(largest < 1.0);
  }
  MESSAGE("plants 30 deviations out that the controller does not stabilize: " << unstable_beyond << " of 6000");
  CHECK(unstable_beyond > 0);
}

TEST_CASE("robustness ratio: along one direction it bounds the exact destabilizing perturbation, tightly where the crossing is at z = 1") {
  // For C = v v' the ratio is max |J v| / |Acl| = 1 / t_min, and the smallest t with a root on
  // the unit circle (bisection on the companion-matrix roots) is at least t_min.
  const RobustnessGrid grid(0.9, 4.0, 0.05);
  const ControllerCoefficients<2> c = design(kTheta, 0.9, 4.0, 0.05);
  auto destabilizing = [&](const Vector4& v) {
    double lo = 0.0, hi = 1.0;
    while (spectral_radius(kTheta + hi * v, c) < 1.0) hi *= 2.0;
    for (int k = 0; k < 60; ++k) {
      const double mid = 0.5 * (lo + hi);
      (spectral_radius(kTheta + mid * v, c) < 1.0 ? lo : hi) = mid;
    }
    return lo;
  };
  std::mt19937 rng(11);
  std::normal_distribution<double> g(0.0, 1.0);
  for (int trial = 0; trial < 30; ++trial) {
    Vector4 v;
    for (int i = 0; i < 4; ++i) v(i) = g(rng) * (i < 2 ? 1.0 : 0.05);
    if (trial % 2) v = -v;
    const double ratio = robustness_ratio<2>(c, kTheta, v * v.transpose(), 1.0, grid);
    const double t = destabilizing(v);
    CAPTURE(trial);
    CHECK(ratio * t >= 1.0 - 1e-6);
  }
  // B(1) shrinking to 0 along (0, 0, -1, -1): the root crosses at z = 1 exactly when B(1) = 0,
  // where the ratio's DC term is |dB(1)| / |B(1)| (R(1) = 0, G(1) = D(1) Ao(1) / B(1)).
  const Vector4 v(0.0, 0.0, -1.0, -1.0);
  const double t = destabilizing(v);
  const double ratio = robustness_ratio<2>(c, kTheta, v * v.transpose(), 1.0, grid);
  MESSAGE("B(1) direction: destabilizing t " << t << " (B(1)/2 = " << (kTheta(2) + kTheta(3)) / 2 << "), 1 / ratio " << 1.0 / ratio);
  CHECK(t == doctest::Approx((kTheta(2) + kTheta(3)) / 2).epsilon(1e-6));
  CHECK(ratio * t >= 1.0 - 1e-9);
  CHECK(ratio * t < 1.6);
}

TEST_CASE("robustness grid: the log grid finds the dense sweep's worst frequency, slow to fast and light to heavy damping") {
  std::mt19937 rng(3);
  struct Case {
    double zeta, wn, Ts, observer;
  };
  for (const Case k : {Case{0.9, 4.0, 0.05, 0.0}, Case{0.1, 4.0, 0.05, 0.0}, Case{0.3, 10.0, 0.05, 0.5}, Case{2.0, 1.0, 0.05, 0.0},
                       Case{0.9, 4.0, 0.001, 0.0}, Case{0.5, 40.0, 0.01, 0.3}}) {
    // A motor with a 0.22 s mechanical time constant at this Ts: an integrator and a pole.
    const double pole = std::exp(-k.Ts / 0.22);
    const double gain = 4.6 * (k.Ts - 0.22 * (1.0 - pole));
    const Vector4 theta(-(1.0 + pole), pole, gain, gain * 0.96);
    const ControllerCoefficients<2> c = design(theta, k.zeta, k.wn, k.Ts, k.observer);
    const RobustnessGrid grid(k.zeta, k.wn, k.Ts);
    const Matrix4 C = random_covariance(rng) * 1e-6;
    const double on_grid = robustness_ratio<2>(c, theta, C, 1.0, grid);
    const double dense = dense_ratio(c, theta, C);
    CAPTURE(k.zeta);
    CAPTURE(k.wn);
    CAPTURE(k.Ts);
    MESSAGE("zeta " << k.zeta << " wn " << k.wn << " Ts " << k.Ts << ": grid " << on_grid << ", dense " << dense);
    CHECK(on_grid <= dense * (1.0 + 1e-12));
    CHECK(on_grid >= 0.99 * dense);
  }
}

TEST_CASE("robustness ratio: linear in kappa and in the deviation, infinite for a controller that does not stabilize the estimate") {
  std::mt19937 rng(5);
  const RobustnessGrid grid(0.9, 4.0, 0.05);
  const ControllerCoefficients<2> c = design(kTheta, 0.9, 4.0, 0.05);
  const Matrix4 C = random_covariance(rng) * 1e-8;
  const double one = robustness_ratio<2>(c, kTheta, C, 1.0, grid);
  CHECK(robustness_ratio<2>(c, kTheta, C, 3.0, grid) == doctest::Approx(3.0 * one).epsilon(1e-12));
  CHECK(robustness_ratio<2>(c, kTheta, 4.0 * C, 1.0, grid) == doctest::Approx(2.0 * one).epsilon(1e-12));
  CHECK(robustness_ratio<2>(c, kTheta, Matrix4::Zero(), 1.0, grid) == 0.0);
  // The same controller on the reversed plant: positive feedback, no bound applies.
  Vector4 reversed = kTheta;
  reversed.tail<2>() *= -1.0;
  CHECK(std::isinf(robustness_ratio<2>(c, reversed, C, 1.0, grid)));
  // A NaN covariance (no residuals yet) is no verdict of robustness either.
  CHECK(std::isinf(robustness_ratio<2>(c, kTheta, Matrix4::Constant(std::nan("")), 1.0, grid)));
}
