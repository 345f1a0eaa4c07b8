// The Supervisor (core/supervisor.hpp) on its own, with hand-made estimates and designs.
#include <doctest/doctest.h>

#include <cmath>
#include <complex>
#include <limits>
#include <random>
#include <vector>

#include "core/polynomial.hpp"
#include "core/supervisor.hpp"

using namespace selftune;

namespace {

using Sup = Supervisor<2>;
using Vector = Sup::Vector;

/// theta = [a1, a2, b1, b2].
Vector theta_of(double a1, double a2, double b1, double b2) {
  Vector v;
  v << a1, a2, b1, b2;
  return v;
}

/// The paper motor's estimate at t = 25 s (docs/algorithms.md section 7).
const Vector kPlant = theta_of(-1.805670, 0.805670, 0.0447537, 0.0430352);

DesignResult<2> design_for(const Vector& theta, double min_rcond = 1e-9) {
  const auto d = desired_polynomial(1.0, 2.0, 0.05);
  return design_pole_placement<2>({theta(0), theta(1)}, {theta(2), theta(3)}, d, min_rcond);
}

/// The design judged: true when ok.
bool observe(Sup& sup, const DesignResult<2>& design, const Vector& theta, const SupervisorConfig& config) {
  return sup.observe_design(design, theta, config) == DesignVerdict::ok;
}

bool same(const ControllerCoefficients<2>& x, const ControllerCoefficients<2>& y) {
  return x.beta == y.beta && x.alpha == y.alpha && x.T == y.T;
}

SupervisorConfig window_of(int samples) {
  SupervisorConfig config;
  config.converge_window = samples;
  return config;
}

/// Feeds `updates` estimator updates of a constant theta with the deviations `std`.
void feed(Sup& sup, const SupervisorConfig& config, const Vector& theta, int updates,
          const Vector& std = Vector::Zero()) {
  for (int i = 0; i < updates; ++i) sup.track_convergence(config, 1000, theta, std);
}

/// `updates` samples of identification: each judges `design` from the estimate `theta_at(i)`
/// with the robustness `robustness`, then feeds that estimate to the convergence test.
template <typename ThetaAt>
void identify(Sup& sup, const SupervisorConfig& config, const DesignResult<2>& design, ThetaAt theta_at,
              double robustness, int updates) {
  for (int i = 0; i < updates; ++i) {
    const Vector theta = theta_at(i);
    sup.observe_design(design, theta, config, true, robustness);
    sup.track_convergence(config, 1000, theta, Vector::Zero());
  }
}

/// The same for the constant estimate kPlant.
void identify(Sup& sup, const SupervisorConfig& config, const DesignResult<2>& design, double robustness, int updates) {
  identify(sup, config, design, [](int) { return kPlant; }, robustness, updates);
}

/// A supervisor that has converged on kPlant (three windows of 3) and judged its design valid.
Sup converged_supervisor(const SupervisorConfig& config) {
  Sup sup;
  feed(sup, config, kPlant, 9);
  REQUIRE(sup.converged());
  REQUIRE(observe(sup, design_for(kPlant), kPlant, config));
  return sup;
}

}  // namespace

TEST_CASE("supervisor: a valid design becomes the controller") {
  Sup sup;
  CHECK_FALSE(sup.has_controller());
  const auto design = design_for(kPlant);
  REQUIRE(design.ok);
  CHECK(observe(sup, design, kPlant, SupervisorConfig{}));
  CHECK(sup.estimate_valid());
  CHECK(sup.has_controller());
  CHECK(same(sup.controller(), design.controller));
}

TEST_CASE("supervisor: a gain of the wrong sign is refused and the last good controller kept") {
  const SupervisorConfig config = window_of(3);
  Sup sup = converged_supervisor(config);
  const auto good = design_for(kPlant).controller;

  const Vector flipped = theta_of(kPlant(0), kPlant(1), -kPlant(2), -kPlant(3));
  const auto design = design_for(flipped);
  REQUIRE(design.ok);  // the design itself is fine: only the sign refuses it
  REQUIRE_FALSE(same(design.controller, good));
  CHECK_FALSE(observe(sup, design, flipped, config));
  CHECK_FALSE(sup.estimate_valid());
  CHECK(sup.has_controller());
  CHECK(same(sup.controller(), good));
  CHECK_FALSE(sup.converged());  // a refused design clears convergence

  // With gain_sign -1 the same estimate is the expected one, and kPlant's is refused.
  SupervisorConfig negative = config;
  negative.gain_sign = -1;
  CHECK(observe(sup, design, flipped, negative));
  CHECK(same(sup.controller(), design.controller));
  CHECK_FALSE(observe(sup, design_for(kPlant), kPlant, negative));
  CHECK(same(sup.controller(), design.controller));
}

TEST_CASE("supervisor: a B(1) of exactly 0 is refused") {
  Sup sup;
  const Vector zero_gain = theta_of(kPlant(0), kPlant(1), 0.05, -0.05);
  CHECK_FALSE(observe(sup, design_for(zero_gain), zero_gain, SupervisorConfig{}));
  CHECK_FALSE(sup.has_controller());
}

TEST_CASE("supervisor: an ill-conditioned design is refused") {
  Sup sup;
  REQUIRE(observe(sup, design_for(kPlant), kPlant, SupervisorConfig{}));
  const auto good = sup.controller();

  // A = (1 - 0.5 z^-1)(1 - 0.9 z^-1) and B = 0.1 z^-1 - (0.05 - 1e-13) z^-2 share a root
  // but for 1e-13: the Sylvester matrix's rcond is about 1e-15, below min_rcond 1e-9. B(1) > 0.
  const Vector common = theta_of(-1.4, 0.45, 0.1, -0.05 + 1e-13);
  const auto design = design_for(common);
  REQUIRE(std::isfinite(design.rcond));
  CHECK(design.rcond < 1e-9);
  CHECK_FALSE(design.ok);
  CHECK_FALSE(observe(sup, design, common, SupervisorConfig{}));
  CHECK(same(sup.controller(), good));

  // The same estimate with min_rcond 0 passes the design, and the supervisor still refuses what
  // a near-cancellation gives: a controller with a root of F far outside the unit circle.
  const auto loose = design_for(common, 0.0);
  REQUIRE(loose.ok);
  MESSAGE("near-cancellation alpha " << loose.controller.alpha[0]);
  CHECK(sup.observe_design(loose, common, SupervisorConfig{}) ==
        DesignVerdict::unstable_controller);
  CHECK(same(sup.controller(), good));

  // A hand-made design that is not ok is refused whatever its coefficients.
  DesignResult<2> refused = design_for(kPlant);
  refused.ok = false;
  refused.controller.T = 123.0;
  CHECK_FALSE(observe(sup, refused, kPlant, SupervisorConfig{}));
  CHECK(sup.controller().T != 123.0);
}

TEST_CASE("supervisor: a non-finite estimate is refused") {
  Sup sup;
  REQUIRE(observe(sup, design_for(kPlant), kPlant, SupervisorConfig{}));
  const auto good = sup.controller();
  Vector bad = kPlant;
  bad(1) = std::numeric_limits<double>::quiet_NaN();
  CHECK_FALSE(observe(sup, design_for(kPlant), bad, SupervisorConfig{}));
  CHECK(same(sup.controller(), good));
}

TEST_CASE("supervisor: convergence needs two consecutive steady windows") {
  const SupervisorConfig config = window_of(3);
  Sup sup;
  // Window 1 moves from the zero snapshot to kPlant: not steady.
  feed(sup, config, kPlant, 3);
  CHECK(sup.steady_windows() == 0);
  // Window 2 steady: one is not enough.
  feed(sup, config, kPlant, 3);
  CHECK(sup.steady_windows() == 1);
  CHECK_FALSE(sup.converged());
  // Window 3 steady: converged at its last update, not before.
  feed(sup, config, kPlant, 2);
  CHECK_FALSE(sup.converged());
  feed(sup, config, kPlant, 1);
  CHECK(sup.steady_windows() == 2);
  CHECK(sup.converged());
}

TEST_CASE("supervisor: a moving window in between restarts the count") {
  const SupervisorConfig config = window_of(3);
  Sup sup;
  feed(sup, config, kPlant, 6);  // moved, steady
  REQUIRE(sup.steady_windows() == 1);
  // b1 moves by 10 % (> converge_tolerance 5 %) over the next window.
  const Vector moved = theta_of(kPlant(0), kPlant(1), 1.1 * kPlant(2), kPlant(3));
  feed(sup, config, moved, 3);
  CHECK(sup.steady_windows() == 0);
  feed(sup, config, moved, 3);
  CHECK(sup.steady_windows() == 1);
  CHECK_FALSE(sup.converged());
  feed(sup, config, moved, 3);
  CHECK(sup.converged());

  // A move of 4 % is below the 5 % tolerance: steady.
  Sup other;
  feed(other, config, kPlant, 3);
  feed(other, config, theta_of(kPlant(0), kPlant(1), 1.04 * kPlant(2), kPlant(3)), 3);
  CHECK(other.steady_windows() == 1);
}

TEST_CASE("supervisor: converge_window 0 means the loop's default window") {
  Sup sup;
  const SupervisorConfig config;  // converge_window 0
  const Vector none = Vector::Zero();
  for (int i = 0; i < 3 * 7 - 1; ++i) sup.track_convergence(config, 7, kPlant, none);
  CHECK_FALSE(sup.converged());
  sup.track_convergence(config, 7, kPlant, none);
  CHECK(sup.converged());
}

TEST_CASE("supervisor: converge_max_std with NaN deviations does not count as converged") {
  SupervisorConfig config = window_of(3);
  config.converge_max_std = 0.05;
  const double nan = std::numeric_limits<double>::quiet_NaN();
  Sup sup;
  feed(sup, config, kPlant, 30, theta_of(nan, nan, nan, nan));
  CHECK(sup.steady_windows() == 0);
  CHECK_FALSE(sup.converged());

  // One NaN is enough to hold it back.
  Sup one;
  feed(one, config, kPlant, 30, theta_of(1e-6, 1e-6, nan, 1e-6));
  CHECK_FALSE(one.converged());

  // Small deviations (below 5 % of the part's scale) converge in three windows.
  Sup small;
  const Vector std_small = theta_of(1e-3, 1e-3, 1e-3, 1e-3);  // b scale 0.0448: 2.2 %
  feed(small, config, kPlant, 9, std_small);
  CHECK(small.converged());

  // A b deviation of 10 % of the b scale does not.
  Sup large;
  feed(large, config, kPlant, 30, theta_of(1e-3, 1e-3, 1e-3, 0.1 * kPlant(2)));
  CHECK_FALSE(large.converged());

  // Without converge_max_std the same NaN deviations do not matter and are not even asked for.
  int asked = 0;
  const auto count = [&asked, nan]() {
    ++asked;
    return theta_of(nan, nan, nan, nan);
  };
  Sup off;
  for (int i = 0; i < 9; ++i) off.track_convergence(window_of(3), 1000, kPlant, count);
  CHECK(off.converged());
  CHECK(asked == 0);
  // With it, asked once per window only.
  Sup on;
  for (int i = 0; i < 9; ++i) on.track_convergence(config, 1000, kPlant, count);
  CHECK(asked == 3);
}

TEST_CASE("supervisor: mode auto picks adaptive only when converged and valid, else the PD") {
  const SupervisorConfig config = window_of(3);
  DigitalPd pd;

  SUBCASE("valid but not converged: the PD") {
    Sup sup;
    REQUIRE(observe(sup, design_for(kPlant), kPlant, config));
    CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);
  }
  SUBCASE("converged and valid: adaptive") {
    Sup sup = converged_supervisor(config);
    CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
    CHECK(sup.active() == ActiveController::adaptive);
  }
  SUBCASE("converged, then an invalid design: a running adaptive loop keeps its last good controller") {
    Sup sup = converged_supervisor(config);
    REQUIRE(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
    const ControllerCoefficients<2> good = sup.controller();
    const Vector flipped = theta_of(kPlant(0), kPlant(1), -kPlant(2), -kPlant(3));
    REQUIRE_FALSE(observe(sup, design_for(flipped), flipped, config));
    CHECK_FALSE(sup.converged());
    CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
    CHECK(same(sup.controller(), good));
  }
  SUBCASE("refused for a whole window while the output saturates: the PD (model_invalid)") {
    for (const bool saturating : {false, true}) {
      CAPTURE(saturating);
      Sup sup = converged_supervisor(config);
      // One update sets the window: 3 samples here.
      sup.observe_update(kPlant, Vector::Zero(), config, 1000, 0.0);
      REQUIRE(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
      const Vector flipped = theta_of(kPlant(0), kPlant(1), -kPlant(2), -kPlant(3));
      for (int i = 0; i < 5; ++i) {
        observe(sup, design_for(flipped), flipped, config);
        sup.choose(Mode::automatic, false, pd, 0.0, 0.0);
        sup.observe_output(saturating);
      }
      CHECK(sup.model_invalid() == saturating);
      CHECK(sup.active() == (saturating ? ActiveController::pd : ActiveController::adaptive));
      // A design that is not refused (or only as not_robust) ends the run.
      observe(sup, design_for(kPlant), kPlant, config);
      CHECK_FALSE(sup.model_invalid());
    }
  }
  SUBCASE("an invalid design while on the PD: the hand-over waits until converged again") {
    Sup sup = converged_supervisor(config);
    const Vector flipped = theta_of(kPlant(0), kPlant(1), -kPlant(2), -kPlant(3));
    REQUIRE_FALSE(observe(sup, design_for(flipped), flipped, config));
    CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);
    // Valid again but not converged: still the PD.
    REQUIRE(observe(sup, design_for(kPlant), kPlant, config));
    CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);
    feed(sup, config, kPlant, 6);  // snapshot already kPlant: two steady windows
    CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  }
  SUBCASE("a reset estimator takes a running adaptive loop back to the PD") {
    Sup sup = converged_supervisor(config);
    REQUIRE(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
    sup.reset(kPlant);
    CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);
  }
  SUBCASE("never a design: the PD") {
    Sup sup;
    feed(sup, config, kPlant, 9);
    REQUIRE(sup.converged());
    CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);
  }
}

TEST_CASE("supervisor: modes off, pd and adaptive") {
  DigitalPd pd;
  Sup sup;
  CHECK(sup.choose(Mode::off, false, pd, 0.0, 0.0) == ActiveController::off);
  CHECK(sup.choose(Mode::pd, false, pd, 0.0, 0.0) == ActiveController::pd);
  // Adaptive before any controller: the PD.
  CHECK(sup.choose(Mode::adaptive, false, pd, 0.0, 0.0) == ActiveController::pd);
  REQUIRE(observe(sup, design_for(kPlant), kPlant, SupervisorConfig{}));
  CHECK(sup.choose(Mode::adaptive, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  // Adaptive keeps the last good controller through an invalid design, not converged.
  const Vector flipped = theta_of(kPlant(0), kPlant(1), -kPlant(2), -kPlant(3));
  REQUIRE_FALSE(observe(sup, design_for(flipped), flipped, SupervisorConfig{}));
  CHECK(sup.choose(Mode::adaptive, false, pd, 0.0, 0.0) == ActiveController::adaptive);
}

TEST_CASE("supervisor: hold_off forces off in every mode") {
  Sup sup = converged_supervisor(window_of(3));
  DigitalPd pd;
  for (Mode mode : {Mode::off, Mode::pd, Mode::adaptive, Mode::automatic}) {
    CHECK(sup.choose(mode, true, pd, 0.0, 0.0) == ActiveController::off);
    CHECK(sup.active() == ActiveController::off);
  }
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
}

TEST_CASE("supervisor: hand-overs to the PD are bumpless") {
  const PdConfig config{0.5, 2.5, 0.1};
  Sup sup = converged_supervisor(window_of(3));

  // Adaptive -> PD: the PD continues from the adaptive controller's last output and error.
  DigitalPd pd(config);
  pd.step(3.0, 0.0);  // some derivative state the hand-over must replace
  REQUIRE(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  REQUIRE(sup.choose(Mode::pd, false, pd, 1.5, 0.2) == ActiveController::pd);
  // v(n-1) = 1.5 - 0.5 * 0.2 = 1.4; u(n) = 0.5 * 0.2 + 0.1 * 1.4 + 2.5 * 0 = 0.24.
  CHECK(pd.step(0.2, 0.2) == doctest::Approx(0.24).epsilon(1e-14));

  // Off -> PD: from 0 V.
  DigitalPd from_off(config);
  from_off.step(3.0, 0.0);
  REQUIRE(sup.choose(Mode::off, false, from_off, 9.0, 9.0) == ActiveController::off);
  REQUIRE(sup.choose(Mode::pd, false, from_off, 1.5, 0.2) == ActiveController::pd);
  // v(n-1) = 0 - 0.5 * 0.2 = -0.1; u(n) = 0.1 - 0.01 = 0.09.
  CHECK(from_off.step(0.2, 0.2) == doctest::Approx(0.09).epsilon(1e-14));

  // PD -> PD: no hand-over, the PD's own state goes on.
  DigitalPd stays(config);
  DigitalPd reference(config);
  stays.step(3.0, 0.0);
  reference.step(3.0, 0.0);
  REQUIRE(sup.choose(Mode::pd, false, stays, 1.5, 0.2) == ActiveController::pd);
  CHECK(stays.step(0.2, 3.0) == reference.step(0.2, 3.0));
}

TEST_CASE("supervisor: reset clears convergence and keeps the controller") {
  const SupervisorConfig config = window_of(3);
  Sup sup = converged_supervisor(config);
  const auto good = sup.controller();
  sup.track_convergence(config, 1000, kPlant, Vector::Zero());  // one update into a window

  const Vector theta0 = theta_of(-1.0, 0.1, 0.5, 0.5);
  sup.reset(theta0);
  CHECK_FALSE(sup.converged());
  CHECK(sup.steady_windows() == 0);
  CHECK(sup.has_controller());
  CHECK(same(sup.controller(), good));
  DigitalPd pd;
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);

  // The window count restarts and the snapshot is theta0: the estimate staying at theta0
  // converges after exactly two full windows.
  feed(sup, config, theta0, 5);
  CHECK_FALSE(sup.converged());
  feed(sup, config, theta0, 1);
  CHECK(sup.converged());
}

TEST_CASE("roots_inside agrees with the roots themselves, degrees 1 to 6, radii 0.5 to 1.2") {
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> u(-1.3, 1.3);
  int inside = 0, outside = 0;
  for (int trial = 0; trial < 3000; ++trial) {
    // A polynomial from its roots (conjugate pairs and real ones), so the answer is known.
    const int degree = 1 + trial % 6;
    std::vector<double> poly = {1.0};
    double largest = 0.0;
    for (int k = 0; k < degree;) {
      if (degree - k >= 2 && trial % 2) {
        const std::complex<double> z(u(rng), u(rng));
        poly = poly_multiply(poly, {1.0, -2.0 * z.real(), std::norm(z)});
        largest = std::max(largest, std::abs(z));
        k += 2;
      } else {
        const double z = u(rng);
        poly = poly_multiply(poly, {1.0, -z});
        largest = std::max(largest, std::abs(z));
        k += 1;
      }
    }
    const double radius = 0.5 + 0.7 * (trial % 8) / 7.0;
    if (std::abs(largest - radius) < 1e-6) continue;
    std::array<double, 7> c{};
    for (std::size_t k = 0; k < poly.size(); ++k) c[k] = poly[k];
    // Trailing zeros are roots at the origin: pass the polynomial of its own degree.
    bool got = false;
    switch (degree) {
      case 1: got = roots_inside(std::array<double, 2>{c[0], c[1]}, radius); break;
      case 2: got = roots_inside(std::array<double, 3>{c[0], c[1], c[2]}, radius); break;
      case 3: got = roots_inside(std::array<double, 4>{c[0], c[1], c[2], c[3]}, radius); break;
      case 4: got = roots_inside(std::array<double, 5>{c[0], c[1], c[2], c[3], c[4]}, radius); break;
      case 5: got = roots_inside(std::array<double, 6>{c[0], c[1], c[2], c[3], c[4], c[5]}, radius); break;
      default: got = roots_inside(c, radius); break;
    }
    INFO("trial " << trial << " largest root " << largest << " radius " << radius);
    CHECK(got == (largest < radius));
    (largest < radius ? inside : outside) += 1;
  }
  CHECK(inside > 500);
  CHECK(outside > 500);
  CHECK_FALSE(roots_inside(std::array<double, 3>{1.0, NAN, 0.1}, 1.0));
}

TEST_CASE("supervisor: a controller that is unstable on its own is refused, the last good kept") {
  Sup sup;
  REQUIRE(observe(sup, design_for(kPlant), kPlant, SupervisorConfig{}));
  const auto good = sup.controller();
  // The order-2 fit at 1 ms of a motor with La = 10 mH: alpha = 1.066, F's root at -1.066.
  for (double alpha : {1.066, -1.2, 0.985, -0.99}) {
    CAPTURE(alpha);
    DesignResult<2> design = design_for(kPlant);
    design.controller.alpha[0] = alpha;
    CHECK(sup.observe_design(design, kPlant, SupervisorConfig{}) ==
          DesignVerdict::unstable_controller);
    CHECK(same(sup.controller(), good));
  }
  DesignResult<2> inside = design_for(kPlant);
  inside.controller.alpha[0] = -0.975;  // within the margin of 0.98
  CHECK(sup.observe_design(inside, kPlant, SupervisorConfig{}) == DesignVerdict::ok);
}

TEST_CASE("supervisor: two windows of confident updates with the wrong gain sign, and the response agreeing, confirm a reversed plant") {
  SupervisorConfig config = window_of(10);
  Sup sup;
  const Vector reversed = theta_of(kPlant(0), kPlant(1), -kPlant(2), -kPlant(3));
  const Vector tight = 0.01 * kPlant.cwiseAbs();
  const auto design = design_for(reversed);
  for (int n = 1; n <= 20; ++n) {
    sup.observe_update(reversed, tight, config, 1000, -0.8);
    sup.observe_design(design, reversed, config);
    CHECK(sup.plant_sign_contradicted() == (n >= 20));
  }
  // The settings' sign agreeing with it ends the contradiction at once.
  SupervisorConfig negative = config;
  negative.gain_sign = -1;
  sup.observe_design(design, reversed, negative);
  CHECK_FALSE(sup.plant_sign_contradicted());
  sup.observe_design(design, reversed, config);
  CHECK(sup.plant_sign_contradicted());
  // An update that is not confident (B(1) within 3 deviations of 0) starts the count again.
  sup.observe_update(reversed, 0.6 * kPlant.cwiseAbs(), config, 1000, -0.8);
  sup.observe_design(design, reversed, config);
  CHECK_FALSE(sup.plant_sign_contradicted());
  // Unknown deviations never confirm; nor does the right sign; reset() forgets.
  Sup unknown;
  for (int n = 0; n < 50; ++n) unknown.observe_update(reversed, Vector::Constant(NAN), config, 1000, -0.8);
  unknown.observe_design(design, reversed, config);
  CHECK_FALSE(unknown.plant_sign_contradicted());
  // A confident estimate of the wrong sign that the measured response does not confirm (the
  // PRBS moves the motor the settings' way, or its response is not measured) is not enough.
  for (double correlation : {0.8, 0.0, -0.3}) {
    Sup unconfirmed;
    for (int n = 0; n < 50; ++n) unconfirmed.observe_update(reversed, tight, config, 1000, correlation);
    unconfirmed.observe_design(design, reversed, config);
    CHECK_FALSE(unconfirmed.plant_sign_contradicted());
  }
  Sup right;
  for (int n = 0; n < 50; ++n) right.observe_update(kPlant, tight, config, 1000, -0.8);
  right.observe_design(design_for(kPlant), kPlant, config);
  CHECK_FALSE(right.plant_sign_contradicted());
  for (int n = 0; n < 20; ++n) sup.observe_update(reversed, tight, config, 1000, -0.8);
  sup.reset(reversed);
  sup.observe_design(design, reversed, config);
  CHECK_FALSE(sup.plant_sign_contradicted());
}

TEST_CASE("supervisor: a design not robust to robust_sigmas deviations is refused; the last good stays, convergence too") {
  SupervisorConfig config = window_of(3);
  Sup sup = converged_supervisor(config);
  const DesignResult<2> good = design_for(kPlant);
  REQUIRE(sup.observe_design(good, kPlant, config, false, 0.1) == DesignVerdict::ok);  // 0.3 at 3 deviations
  const Vector other = theta_of(-1.7, 0.7, 0.05, 0.045);
  const DesignResult<2> uncertain = design_for(other);
  // 0.34 for one deviation: 1.02 at the default 3.
  CHECK(sup.observe_design(uncertain, other, config, false, 0.34) == DesignVerdict::not_robust);
  CHECK(same(sup.controller(), good.controller));
  CHECK(sup.converged());  // the estimate is no worse; only this design is not vouched for
  CHECK_FALSE(sup.estimate_valid());
  // Just below the bound, and with the check off, it is adopted.
  CHECK(sup.observe_design(uncertain, other, config, false, 0.33) == DesignVerdict::ok);
  CHECK(same(sup.controller(), uncertain.controller));
  config.robust_sigmas = 0.0;
  CHECK(sup.observe_design(good, kPlant, config, false, 1e6) == DesignVerdict::ok);
  // An unknown uncertainty (NaN: too few updates) is not judged.
  config.robust_sigmas = 3.0;
  CHECK(sup.observe_design(good, kPlant, config, false, std::nan("")) == DesignVerdict::ok);
  CHECK(std::string(to_string(DesignVerdict::not_robust)) == "not_robust");
}

TEST_CASE("supervisor: auto hands over only on an ok design; a running adaptive loop keeps its controller through refusals") {
  SupervisorConfig config = window_of(3);
  Sup sup = converged_supervisor(config);
  DigitalPd pd;
  const DesignResult<2> good = design_for(kPlant);
  REQUIRE(sup.observe_design(good, kPlant, config, false, 2.0) == DesignVerdict::not_robust);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);  // no hand-over
  REQUIRE(sup.observe_design(good, kPlant, config, false, 0.1) == DesignVerdict::ok);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  REQUIRE(sup.observe_design(good, kPlant, config, false, 2.0) == DesignVerdict::not_robust);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);  // kept
  // ... and through any other refusal (a confirmed wrong sign is the safety path's fault).
  REQUIRE(sup.observe_design(design_for(theta_of(-1.8, 0.8, -0.04, -0.04)), theta_of(-1.8, 0.8, -0.04, -0.04), config) ==
          DesignVerdict::wrong_gain_sign);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  // Once on the PD, the hand-over needs an ok design again.
  sup.choose(Mode::pd, false, pd, 0.0, 0.0);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);
}

TEST_CASE("supervisor: convergence by uncertainty: a moving but precise estimate converges, a still but uncertain one does not") {
  const SupervisorConfig config = window_of(3);
  const DesignResult<2> design = design_for(kPlant);
  // An estimate that moves by 10 % every window: never steady by movement.
  auto moving = [](int i) { return theta_of(-1.8 * (1.0 + 0.1 * (i % 2)), 0.8, 0.045 * (1.0 + 0.1 * (i % 2)), 0.043); };
  Sup sup;
  identify(sup, config, design, moving, 0.2 / 3.0, 12);  // robust to 6 deviations: "precise"
  CHECK(sup.converged());
  Sup imprecise;  // the same, robust to 3 deviations but not to 6
  identify(imprecise, config, design, moving, 0.8 / 3.0, 12);
  CHECK_FALSE(imprecise.converged());
  // A still estimate whose design is not robust: still, but not converged.
  Sup uncertain;
  identify(uncertain, config, design, 0.5, 12);
  CHECK_FALSE(uncertain.converged());
  // A window with a refused design in it is not precise, however robust the last one is.
  Sup refused;
  for (int i = 0; i < 12; ++i) {
    const bool bad = i % 3 == 1;
    const Vector theta = bad ? theta_of(-1.8, 0.8, -0.04, -0.04) : moving(i);
    refused.observe_design(bad ? design_for(theta) : design, theta, config, true, 0.01);
    refused.track_convergence(config, 1000, moving(i), Vector::Zero());
  }
  CHECK_FALSE(refused.converged());
}

TEST_CASE("supervisor: after a fall-back only a precise model is handed back, and the second fall-back is final") {
  SupervisorConfig config = window_of(3);
  Sup sup = converged_supervisor(config);
  DigitalPd pd;
  const DesignResult<2> design = design_for(kPlant);
  REQUIRE(sup.observe_design(design, kPlant, config, false, 0.2) == DesignVerdict::ok);
  REQUIRE(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  sup.model_mismatch(MonitorVerdict::oscillation, Mode::automatic, config);
  CHECK(sup.reidentifying());
  CHECK_FALSE(sup.fallback_final());
  // Still, robust to 3 deviations but not precise (0.2 x 3 = 0.6 >= 0.5): no hand-back.
  identify(sup, config, design, 0.2, 9);
  CHECK(sup.fallback() == MonitorVerdict::oscillation);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);
  // Precise: handed back.
  identify(sup, config, design, 0.1, 9);
  CHECK(sup.fallback() == MonitorVerdict::ok);
  sup.observe_design(design, kPlant, config, false, 0.1);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  // The second fall-back: no re-identification, and no hand-back however precise the model.
  sup.model_mismatch(MonitorVerdict::overshoot, Mode::automatic, config);
  CHECK(sup.fallback_final());
  CHECK_FALSE(sup.reidentifying());
  identify(sup, config, design, 0.01, 9);
  CHECK(sup.fallback() == MonitorVerdict::overshoot);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::pd);
  // Choosing a mode starts over.
  sup.clear_fallback();
  CHECK_FALSE(sup.fallback_final());
  CHECK(sup.fallback() == MonitorVerdict::ok);
  sup.observe_design(design, kPlant, config, false, 0.01);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  // A step answered as designed between two fall-backs: the second is a new fault, not final.
  sup.model_mismatch(MonitorVerdict::overshoot, Mode::automatic, config);
  identify(sup, config, design, 0.01, 9);
  sup.observe_design(design, kPlant, config, false, 0.01);
  REQUIRE(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  sup.model_proven();
  sup.model_mismatch(MonitorVerdict::oscillation, Mode::automatic, config);
  CHECK_FALSE(sup.fallback_final());
  CHECK(sup.reidentifying());
  // Without it, the next is final.
  identify(sup, config, design, 0.01, 9);
  sup.observe_design(design, kPlant, config, false, 0.01);
  REQUIRE(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
  sup.model_mismatch(MonitorVerdict::chatter, Mode::automatic, config);
  CHECK(sup.fallback_final());
  sup.clear_fallback();
  CHECK_FALSE(sup.fallback_final());
  CHECK(sup.fallback() == MonitorVerdict::ok);
  sup.observe_design(design, kPlant, config, false, 0.01);
  CHECK(sup.choose(Mode::automatic, false, pd, 0.0, 0.0) == ActiveController::adaptive);
}
