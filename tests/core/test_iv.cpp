// Recursive instrumental variables (core/iv.hpp), the loop's estimator around it
// (core/estimator.hpp) and the estimates' deviation (core/uncertainty.hpp): docs/algorithms.md
// sections 3.1 and 3.2.
#include <doctest/doctest.h>

#include <Eigen/Dense>

#include <cmath>
#include <random>

#include "core/estimator.hpp"
#include "core/iv.hpp"
#include "core/loop.hpp"
#include "core/prbs.hpp"
#include "core/uncertainty.hpp"

using namespace selftune;

namespace {

using Vector4 = Eigen::Vector4d;

/// One sample of a data set: regressor, instrument, measurement.
struct Row {
  Vector4 phi, zeta;
  double y;
};

/// An order-2 ARX system y = theta' phi + w with white input and white equation error w, and
/// the instrument built from the noise-free system driven by the same input (uncorrelated
/// with w, correlated with phi).
std::vector<Row> iv_data(const Vector4& theta, int count, double noise, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<double> white(0.0, 1.0);
  std::array<double, 2> y_past{}, u_past{}, x_past{};
  std::vector<Row> rows;
  for (int n = 0; n < count; ++n) {
    const Vector4 phi = arx_regressor<2>(y_past, u_past);
    const Vector4 zeta = arx_regressor<2>(x_past, u_past);
    const double y = theta.dot(phi) + noise * white(rng);
    rows.push_back({phi, zeta, y});
    y_past = {y, y_past[0]};
    x_past = {theta.dot(zeta), x_past[0]};
    u_past = {white(rng), u_past[0]};
  }
  return rows;
}

ErlsConfig config(double lambda, double delta) {
  ErlsConfig c;
  c.lambda = lambda;
  c.delta = delta;
  return c;
}

}  // namespace

TEST_CASE("recursive IV equals the batch exponentially weighted IV solution") {
  // theta_n = (lambda^n delta I + sum lambda^(n-k) zeta phi')^-1 (lambda^n delta theta0 + sum lambda^(n-k) zeta y),
  // solved directly at every sample.
  for (const double lambda : {0.95, 1.0}) {
    INFO("lambda " << lambda);
    const double delta = 0.1;
    const Vector4 theta0(0.1, -0.2, 0.3, 0.4);
    RecursiveIv<4> iv;
    iv.retune(config(lambda, delta));
    iv.reset(theta0);
    Eigen::Matrix4d R = delta * Eigen::Matrix4d::Identity();
    Vector4 rhs = delta * theta0;
    for (const Row& row : iv_data(Vector4(-1.2, 0.5, 1.0, 0.5), 200, 0.1, 3)) {
      REQUIRE(iv.update(row.phi, row.zeta, row.y) == ErlsResult::updated);
      R = lambda * R + row.zeta * row.phi.transpose();
      rhs = lambda * rhs + row.zeta * row.y;
      const Vector4 batch = R.partialPivLu().solve(rhs);
      for (int i = 0; i < 4; ++i) REQUIRE(iv.theta()(i) == doctest::Approx(batch(i)).epsilon(1e-9).scale(1.0));
      // P is the inverse of the weighted cross-information matrix (not symmetric).
      REQUIRE((iv.covariance() * R - Eigen::Matrix4d::Identity()).cwiseAbs().maxCoeff() < 1e-9);
    }
  }
}

TEST_CASE("recursive IV with the regressor as its instrument is ERLS") {
  Erls<4> erls(config(0.97, 1e-2));
  RecursiveIv<4> iv;
  iv.retune(config(0.97, 1e-2));
  iv.reset(Vector4::Zero());
  for (const Row& row : iv_data(Vector4(-1.5, 0.7, 0.5, 0.3), 300, 0.05, 4)) {
    erls.update(row.phi, row.y);
    iv.update(row.phi, row.phi, row.y);
    REQUIRE((iv.theta() - erls.theta()).cwiseAbs().maxCoeff() < 1e-10);
  }
}

TEST_CASE("IV is unbiased where least squares is not: coloured equation error") {
  // w = v + 0.9 v(n-1) is correlated with y(n-1) in phi: least squares is biased, the
  // instrument from the noise-free system is not correlated with w.
  const Vector4 truth(-1.5, 0.7, 1.0, 0.5);
  std::mt19937 rng(11);
  std::normal_distribution<double> white(0.0, 1.0);
  std::array<double, 2> y_past{}, u_past{}, x_past{};
  double v_previous = 0.0;
  Erls<4> erls(config(1.0, 1e-3));
  RecursiveIv<4> iv;
  iv.retune(config(1.0, 1e-3));
  iv.reset(Vector4::Zero());
  for (int n = 0; n < 20000; ++n) {
    const Vector4 phi = arx_regressor<2>(y_past, u_past);
    const Vector4 zeta = arx_regressor<2>(x_past, u_past);
    const double v = white(rng);
    const double y = truth.dot(phi) + v + 0.9 * v_previous;
    v_previous = v;
    erls.update(phi, y);
    iv.update(phi, zeta, y);
    y_past = {y, y_past[0]};
    x_past = {truth.dot(zeta), x_past[0]};
    u_past = {white(rng), u_past[0]};
  }
  MESSAGE("ERLS " << erls.theta().transpose() << ", IV " << iv.theta().transpose());
  CHECK((erls.theta() - truth).cwiseAbs().maxCoeff() > 0.1);
  CHECK((iv.theta() - truth).cwiseAbs().maxCoeff() < 0.02);
}

TEST_CASE("an instrument nearly orthogonal to the regressor, or a non-finite update, is rejected") {
  RecursiveIv<4> iv;
  iv.retune(config(0.95, 1.0));
  iv.reset(Vector4(1, 2, 3, 4));
  // lambda + phi' P zeta = 0.95 - 0.9 < lambda / 2.
  CHECK(iv.update(Vector4(1, 0, 0, 0), Vector4(-0.9, 0, 0, 0), 1.0) == ErlsResult::rejected);
  CHECK(iv.update(Vector4(1, 0, 0, 0), Vector4(1, 0, 0, 0), NAN) == ErlsResult::rejected);
  CHECK(iv.theta() == Vector4(1, 2, 3, 4));
  CHECK(iv.covariance() == Eigen::Matrix4d::Identity());
  CHECK(iv.update(Vector4(1, 0, 0, 0), Vector4(0.5, 0, 0, 0), 1.0) == ErlsResult::updated);
}

TEST_CASE("the trace bound holds for IV as for ERLS") {
  ErlsConfig c = config(0.5, 1.0);
  c.trace_bound_factor = 10.0;
  RecursiveIv<4> iv;
  iv.retune(c);
  iv.reset(Vector4::Zero());
  // A regressor along one axis: P doubles every sample in the three others.
  for (int n = 0; n < 50; ++n) REQUIRE(iv.update(Vector4(1, 0, 0, 0), Vector4(1, 0, 0, 0), 0.0) == ErlsResult::updated);
  CHECK(iv.covariance().trace() == doctest::Approx(40.0));
}

namespace {

/// The closed loop the iv method sees on a rig, with an exact order-2 ARX plant: PD, PRBS,
/// saturation, optional white sensor noise. Records the signals the estimator gets.
struct ClosedLoopRun {
  std::vector<double> y, u, prbs, r;  ///< y measured; u applied
};

ClosedLoopRun arx_closed_loop(const Vector4& theta, int count, double noise, unsigned seed, double limit = 10.0) {
  std::mt19937 rng(seed);
  std::normal_distribution<double> white(0.0, noise);
  PrbsConfig pc;
  Prbs prbs(pc);
  DigitalPd pd;
  ClosedLoopRun run;
  std::array<double, 2> y_past{}, u_past{};  // of the noise-free output
  double err_previous = 0.0;
  for (int n = 0; n < count; ++n) {
    const double r = n < 20 ? 0.0 : 1.0;
    const double y_true = theta.dot(arx_regressor<2>(y_past, u_past));
    const double y = y_true + (noise > 0.0 ? white(rng) : 0.0);
    const double err = r - y;
    const double p = n >= 40 ? prbs.next() : 0.0;
    const double u = std::clamp(pd.step(err, err_previous) + p, -limit, limit);
    err_previous = err;
    run.y.push_back(y);
    run.u.push_back(u);
    run.prbs.push_back(p);
    run.r.push_back(r);
    y_past = {y_true, y_past[0]};
    u_past = {u, u_past[0]};
  }
  return run;
}

const Vector4 kMotor(-1.80563537652512, 0.80563537652512, 0.04475349765659821, 0.04303630589213116);

}  // namespace

TEST_CASE("the instrument's auxiliary loop with the true model reproduces the noise-free loop exactly") {
  // Without noise and with theta_aux the plant, x(n) = y(n) and ux(n) = u(n): the instrument is
  // the prefiltered regressor itself. And the prefilter is the convolution with (k + 1) c^k.
  const double c = std::exp(-0.05 / 0.2);
  const ClosedLoopRun run = arx_closed_loop(kMotor, 300, 0.0, 1);
  IvInstrument<2> instrument;
  instrument.configure(c, PdConfig{}, 10.0);
  std::array<double, 2> y_past{}, u_past{};
  for (std::size_t n = 0; n < run.y.size(); ++n) {
    const Vector4 phi = arx_regressor<2>(y_past, u_past);
    instrument.filter(run.y[n], u_past[0]);
    double direct = 0.0;
    for (std::size_t k = 0; k <= n; ++k) direct += static_cast<double>(k + 1) * std::pow(c, static_cast<double>(k)) * run.y[n - k];
    REQUIRE(instrument.output() == doctest::Approx(direct).epsilon(1e-12));
    if (n == 50) instrument.start(phi, run.r[n - 1], run.prbs[n - 1]);
    if (n >= 50) {
      const Vector4 zeta = instrument.instrument(), phi_f = instrument.regressor();
      for (int i = 0; i < 4; ++i) REQUIRE(zeta(i) == doctest::Approx(phi_f(i)).epsilon(1e-9));
      REQUIRE(instrument.advance(kMotor, run.r[n], run.prbs[n]) == doctest::Approx(run.y[n]).epsilon(1e-9));
    }
    y_past = {run.y[n], y_past[0]};
    u_past = {run.u[n], u_past[0]};
  }
}

namespace {

/// Runs the loop's Estimator over a recorded closed loop, updating at every sample from
/// `first` on.
template <int N = 2>
Estimator<N> estimate(const ClosedLoopRun& run, EstimatorMethod method, double lambda, int first = 40) {
  LoopSettings settings;
  settings.estimator.method = method;
  settings.estimator.erls.lambda = lambda;
  Estimator<N> estimator;
  estimator.configure(settings, Eigen::Matrix<double, 2 * N, 1>::Zero());
  std::array<double, N> y_past{}, u_past{};
  for (std::size_t n = 0; n < run.y.size(); ++n) {
    const auto phi = arx_regressor<N>(y_past, u_past);
    const bool identify = static_cast<int>(n) >= first;
    estimator.begin_sample(phi, run.y[n], identify);
    if (identify) estimator.update(phi, run.y[n]);
    estimator.record_input(run.r[n], run.prbs[n]);
    for (int k = N - 1; k > 0; --k) {
      y_past[k] = y_past[k - 1];
      u_past[k] = u_past[k - 1];
    }
    y_past[0] = run.y[n];
    u_past[0] = run.u[n];
  }
  return estimator;
}

}  // namespace

TEST_CASE("the iv estimator recovers an exact plant, and removes most of ERLS's bias under sensor noise") {
  const ClosedLoopRun exact = arx_closed_loop(kMotor, 600, 0.0, 1);
  const Estimator<2> clean = estimate(exact, EstimatorMethod::iv, 0.95);
  CHECK(clean.iv_reporting());
  for (int i = 0; i < 4; ++i) CHECK(clean.theta()(i) == doctest::Approx(kMotor(i)).epsilon(1e-6));

  // 10 mrad of white sensor noise, a long memory so that the bias shows above the spread.
  const ClosedLoopRun noisy = arx_closed_loop(kMotor, 20000, 0.01, 2);
  const Vector4 erls = estimate(noisy, EstimatorMethod::erls, 0.999).theta();
  const Vector4 iv = estimate(noisy, EstimatorMethod::iv, 0.999).theta();
  const auto relative = [](const Vector4& theta) {
    Vector4 r;
    for (int i = 0; i < 4; ++i) r(i) = std::abs(theta(i) - kMotor(i)) / std::abs(kMotor(i));
    return r;
  };
  MESSAGE("ERLS relative errors " << relative(erls).transpose() << ", IV " << relative(iv).transpose());
  CHECK(relative(erls)(1) > 0.2);  // a2: least squares' bias
  CHECK(relative(iv).maxCoeff() < 0.05);
}

TEST_CASE("the predicted deviation matches the spread over Monte Carlo runs with white equation error") {
  // Where the derivation is exact (white w): ERLS, and IV with a noise-free instrument, at
  // lambda 0.95 (stationary: sigma^2 P / (1 + lambda) for ERLS) and lambda 1 after 40 samples
  // (the start still matters: sigma^2 P).
  const Vector4 truth(-1.5, 0.7, 1.0, 0.5);
  for (const double lambda : {0.95, 1.0}) {
    const int samples = lambda < 1.0 ? 400 : 40;
    constexpr int kRuns = 400;
    std::vector<Vector4> erls_theta, iv_theta;
    Vector4 erls_predicted = Vector4::Zero(), iv_predicted = Vector4::Zero();
    for (int run = 0; run < kRuns; ++run) {
      Erls<4> erls(config(lambda, 1e-3));
      EstimateSpread<4> erls_spread;
      erls_spread.reset();
      RecursiveIv<4> iv;
      iv.retune(config(lambda, 1e-3));
      iv.reset(Vector4::Zero());
      EstimateSpread<4> iv_spread;
      iv_spread.reset();
      for (const Row& row : iv_data(truth, samples, 0.2, 100 + static_cast<unsigned>(run))) {
        const double q = row.phi.dot(erls.covariance() * row.phi);
        REQUIRE(erls.update(row.phi, row.y) == ErlsResult::updated);
        erls_spread.add(row.phi, erls.prediction_error(), lambda + q, lambda);
        // The first samples, under P(0), may meet the guard against a near-orthogonal instrument.
        if (iv.update(row.phi, row.zeta, row.y) == ErlsResult::updated) {
          iv_spread.add(row.zeta, iv.prediction_error(), iv.last_denominator(), lambda);
        }
      }
      erls_theta.push_back(erls.theta());
      iv_theta.push_back(iv.theta());
      erls_predicted += erls_spread.deviation(erls.covariance()).cwiseAbs2();
      iv_predicted += iv_spread.deviation(iv.covariance()).cwiseAbs2();
    }
    const auto spread = [](const std::vector<Vector4>& thetas) {
      Vector4 mean = Vector4::Zero(), square = Vector4::Zero();
      for (const auto& t : thetas) mean += t / static_cast<double>(thetas.size());
      for (const auto& t : thetas) square += (t - mean).cwiseAbs2() / static_cast<double>(thetas.size() - 1);
      return Vector4(square.cwiseSqrt());
    };
    const Vector4 erls_ratio = (erls_predicted / kRuns).cwiseSqrt().cwiseQuotient(spread(erls_theta));
    const Vector4 iv_ratio = (iv_predicted / kRuns).cwiseSqrt().cwiseQuotient(spread(iv_theta));
    MESSAGE("lambda " << lambda << ": predicted / empirical deviation, ERLS " << erls_ratio.transpose() << ", IV "
                      << iv_ratio.transpose());
    // 400 runs: the empirical deviation is known to 1 / sqrt(2 * 399) = 3.5 %.
    for (int i = 0; i < 4; ++i) {
      CHECK(erls_ratio(i) == doctest::Approx(1.0).epsilon(0.12));
      CHECK(iv_ratio(i) == doctest::Approx(1.0).epsilon(0.12));
    }
  }
}

TEST_CASE("no deviation before the first update, and after a reset") {
  LoopSettings settings;
  settings.estimator.method = EstimatorMethod::iv;
  Estimator<2> estimator;
  estimator.configure(settings, Vector4::Zero());
  for (int i = 0; i < 4; ++i) CHECK(std::isnan(estimator.theta_std()(i)));
  const ClosedLoopRun run = arx_closed_loop(kMotor, 200, 0.001, 5);
  Estimator<2> used = estimate(run, EstimatorMethod::iv, 0.95);
  for (int i = 0; i < 4; ++i) CHECK(std::isfinite(used.theta_std()(i)));
  used.reset();
  for (int i = 0; i < 4; ++i) CHECK(std::isnan(used.theta_std()(i)));
  CHECK_FALSE(used.iv_reporting());
}
