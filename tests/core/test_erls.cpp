#include <doctest/doctest.h>

#include <Eigen/Dense>

#include <cmath>
#include <random>

#include "core/erls.hpp"
#include "core/loop.hpp"

using namespace selftune;

namespace {

/// Simulates y(n) = -a1 y(n-1) - .. + b1 u(n-1) + .. with white input; returns (phi, y) pairs.
template <int N>
std::vector<std::pair<Eigen::Matrix<double, 2 * N, 1>, double>> arx_data(const std::array<double, 2 * N>& theta,
                                                                         int count, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<double> white(0.0, 1.0);
  std::array<double, N> y_past{}, u_past{};
  std::vector<std::pair<Eigen::Matrix<double, 2 * N, 1>, double>> data;
  Eigen::Matrix<double, 2 * N, 1> th;
  for (int i = 0; i < 2 * N; ++i) th(i) = theta[i];
  for (int n = 0; n < count; ++n) {
    const auto phi = arx_regressor<N>(y_past, u_past);
    const double y = th.dot(phi);
    data.emplace_back(phi, y);
    for (int k = N - 1; k > 0; --k) {
      y_past[k] = y_past[k - 1];
      u_past[k] = u_past[k - 1];
    }
    y_past[0] = y;
    u_past[0] = white(rng);
  }
  return data;
}

}  // namespace

TEST_CASE("ERLS recovers an exact second-order ARX system") {
  const std::array<double, 4> truth = {-1.5, 0.7, 0.5, 0.3};
  Erls<4> erls(ErlsConfig{0.95, 1e-3});
  // 400 samples: the prior's weight lambda^n delta has decayed to 1e-12.
  for (const auto& [phi, y] : arx_data<2>(truth, 400, 1)) REQUIRE(erls.update(phi, y) == ErlsResult::updated);
  for (int i = 0; i < 4; ++i) CHECK(erls.theta()(i) == doctest::Approx(truth[i]).epsilon(1e-9));
  CHECK(std::abs(erls.prediction_error()) < 1e-9);
}

TEST_CASE("ERLS recovers an exact third-order ARX system") {
  const std::array<double, 6> truth = {-2.2, 1.57, -0.36, 0.04, 0.03, 0.002};
  Erls<6> erls(ErlsConfig{0.95, 1e-4});
  for (const auto& [phi, y] : arx_data<3>(truth, 600, 2)) erls.update(phi, y);
  for (int i = 0; i < 6; ++i) CHECK(erls.theta()(i) == doctest::Approx(truth[i]).epsilon(1e-7));
}

TEST_CASE("ERLS equals the batch exponentially weighted least-squares solution") {
  // Second method: theta_n = (lambda^n delta I + sum lambda^(n-k) phi phi')^-1
  //                          (lambda^n delta theta0 + sum lambda^(n-k) phi y), on noisy data.
  const double lambda = 0.97, delta = 0.1;
  Eigen::Vector4d theta0(0.1, -0.2, 0.3, 0.4);
  Erls<4> erls(ErlsConfig{lambda, delta}, theta0);
  auto data = arx_data<2>({-1.2, 0.5, 1.0, 0.5}, 60, 3);
  std::mt19937 rng(9);
  std::normal_distribution<double> noise(0.0, 0.1);
  for (auto& d : data) d.second += noise(rng);
  Eigen::Matrix4d R = delta * Eigen::Matrix4d::Identity();
  Eigen::Vector4d rhs = delta * theta0;
  for (const auto& [phi, y] : data) {
    erls.update(phi, y);
    R = lambda * R + phi * phi.transpose();
    rhs = lambda * rhs + phi * y;
    const Eigen::Vector4d batch = R.ldlt().solve(rhs);
    for (int i = 0; i < 4; ++i) REQUIRE(erls.theta()(i) == doctest::Approx(batch(i)).epsilon(1e-8).scale(1.0));
    // And P is the inverse of the weighted information matrix.
    REQUIRE((erls.covariance() * R - Eigen::Matrix4d::Identity()).cwiseAbs().maxCoeff() < 1e-8);
  }
}

TEST_CASE("a non-finite update is rejected and changes nothing") {
  Erls<4> erls;
  Eigen::Vector4d phi(-1, -1, 0.3, 0.3);
  erls.update(phi, 1.0);
  const Eigen::Vector4d theta = erls.theta();
  const Eigen::Matrix4d P = erls.covariance();
  CHECK(erls.update(phi, std::nan("")) == ErlsResult::rejected);
  CHECK(erls.update(Eigen::Vector4d(INFINITY, 0, 0, 0), 1.0) == ErlsResult::rejected);
  CHECK(erls.theta() == theta);
  CHECK(erls.covariance() == P);
  erls.reset();
  CHECK(erls.theta() == Eigen::Vector4d::Zero());
  CHECK(erls.covariance_trace() == doctest::Approx(4000.0));
}

TEST_CASE("covariance windup: exponential forgetting grows 1/lambda per sample up to the trace bound") {
  ErlsConfig config;  // lambda 0.95, delta 1e-3, bound 1e4 x trace(P0)
  Erls<4> erls(config);
  // Excite first so P is small, then feed a constant regressor (steady state, PRBS off).
  for (const auto& [phi, y] : arx_data<2>({-1.8, 0.8, 0.045, 0.043}, 100, 4)) erls.update(phi, y);
  const double trace_excited = erls.covariance_trace();
  CHECK(trace_excited < 10.0);
  Eigen::Vector4d phi(-1, -1, 0, 0);
  for (int i = 0; i < 20; ++i) erls.update(phi, 1.0);
  // The three unexcited directions grow like lambda^-n.
  CHECK(erls.covariance_trace() > trace_excited * 2.0);
  for (int i = 0; i < 2000; ++i) erls.update(phi, 1.0);
  CHECK(erls.covariance_trace() == doctest::Approx(config.trace_bound_factor * 4 / 1e-3).epsilon(1e-9));
  config.trace_bound_factor = 1e300;  // effectively unbounded
  Erls<4> unbounded(config);
  for (int i = 0; i < 1200; ++i) unbounded.update(phi, 1.0);  // 60 s at Ts = 0.05
  CHECK(unbounded.covariance_trace() > 1e25);  // docs/algorithms.md: about 1e28 within 60 s
}

TEST_CASE("directional forgetting keeps P bounded without excitation and still converges") {
  ErlsConfig config;
  config.forgetting = Forgetting::directional;
  Erls<4> erls(config);
  const std::array<double, 4> truth = {-1.8, 0.8, 0.045, 0.043};
  // Directional forgetting discounts the prior only along excited directions: slower to wash out.
  for (const auto& [phi, y] : arx_data<2>(truth, 3000, 5)) erls.update(phi, y);
  for (int i = 0; i < 4; ++i) CHECK(erls.theta()(i) == doctest::Approx(truth[i]).epsilon(1e-6));
  const double trace_excited = erls.covariance_trace();
  Eigen::Vector4d phi(-1, -1, 0, 0);
  for (int i = 0; i < 1200; ++i) erls.update(phi, 1.8 - 0.8);  // consistent with the model
  const double trace_minute = erls.covariance_trace();
  for (int i = 0; i < 12000; ++i) erls.update(phi, 1.8 - 0.8);
  // Only the component along phi is re-balanced (to (1 - lambda) / lambda); nothing winds up.
  CHECK(erls.covariance_trace() == doctest::Approx(trace_minute).epsilon(1e-6));
  CHECK(erls.covariance_trace() < 10.0 * trace_excited);
  CHECK(phi.dot(erls.covariance() * phi) == doctest::Approx((1 - 0.95) / 0.95).epsilon(1e-6));
  // P stays symmetric positive definite.
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> eig(erls.covariance());
  CHECK(eig.eigenvalues().minCoeff() > 0.0);
  for (int i = 0; i < 4; ++i) CHECK(erls.theta()(i) == doctest::Approx(truth[i]).epsilon(1e-6));
}

TEST_CASE("ERLS validation") {
  ErlsConfig c;
  c.lambda = 1.2;
  REQUIRE(c.validate());
  CHECK(c.validate()->field == "estimator.lambda");
  CHECK(c.validate()->message == "estimator.lambda 1.2 must be in (0, 1]");
  c.lambda = 0.0;
  CHECK(c.validate()->field == "estimator.lambda");
  c.lambda = 1.0;
  CHECK_FALSE(c.validate());
  c.delta = 0.0;
  CHECK(c.validate()->field == "estimator.delta");
  c.delta = 1e-3;
  c.trace_bound_factor = 0.5;
  CHECK(c.validate()->field == "estimator.trace_bound_factor");
}
