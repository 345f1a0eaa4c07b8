#include <doctest/doctest.h>

#include <cmath>
#include <complex>
#include <random>

#include "core/motor.hpp"
#include "core/polynomial.hpp"
#include "core/pole_placement.hpp"

using namespace selftune;
using C = std::complex<double>;

namespace {

/// Closed-loop characteristic polynomial A (1 - z^-1) F + B G in powers of z^-1.
template <int N>
std::vector<double> closed_loop(const std::array<double, N>& a, const std::array<double, N>& b,
                                const ControllerCoefficients<N>& c) {
  std::vector<double> A = {1.0}, B = {0.0}, F = {1.0}, G;
  for (int k = 0; k < N; ++k) {
    A.push_back(a[k]);
    B.push_back(b[k]);
  }
  for (int k = 0; k < N - 1; ++k) F.push_back(c.alpha[k]);
  for (int k = 0; k <= N; ++k) G.push_back(c.beta[k]);
  return poly_add(poly_multiply(poly_multiply(A, {1.0, -1.0}), F), poly_multiply(B, G));
}

double spectral_radius(const std::vector<double>& poly) {
  double r = 0;
  for (const auto& z : poly_roots_z(poly)) r = std::max(r, std::abs(z));
  return r;
}

const std::array<double, 2> kEq13a = {-1.806, 0.8056};
const std::array<double, 2> kEq13b = {0.04475, 0.043};

}  // namespace

TEST_CASE("reference design of docs/algorithms.md: eq-13 model, zeta 1, wn 2") {
  const auto d = desired_polynomial(1.0, 2.0, 0.05);
  const auto r = design_pole_placement<2>(kEq13a, kEq13b, d, 1e-9);
  REQUIRE(r.ok);
  CHECK(r.controller.beta[0] == doctest::Approx(11.3645).epsilon(5e-6));
  CHECK(r.controller.beta[1] == doctest::Approx(-20.3995).epsilon(5e-6));
  CHECK(r.controller.beta[2] == doctest::Approx(9.13820).epsilon(5e-6));
  CHECK(r.controller.alpha[0] == doctest::Approx(0.487764).epsilon(5e-6));
}

TEST_CASE("desired polynomial: roots at exp(s Ts) for under-, critically and overdamped zeta") {
  const double Ts = 0.05;
  for (double zeta : {0.3, 0.9, 1.0, 1.5, 4.0}) {
    for (double wn : {0.5, 2.0, 10.0}) {
      const auto d = desired_polynomial(zeta, wn, Ts);
      const C root = std::sqrt(C(zeta * zeta - 1.0));
      const C s1 = wn * (-zeta + root), s2 = wn * (-zeta - root);
      const C z1 = std::exp(s1 * Ts), z2 = std::exp(s2 * Ts);
      INFO("zeta " << zeta << " wn " << wn);
      CHECK(d[0] == doctest::Approx(-(z1 + z2).real()).epsilon(1e-13));
      CHECK(d[1] == doctest::Approx((z1 * z2).real()).epsilon(1e-13));
    }
  }
}

TEST_CASE("closed-loop poles equal the desired ones (roots of D plus the origin), order 2, random sweep") {
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> u01(0.0, 1.0);
  int checked = 0;
  for (int trial = 0; trial < 500; ++trial) {
    // Plants from integrating servos to stable and unstable second-order ones.
    const double p1 = 0.2 + 1.0 * u01(rng), p2 = -0.9 + 1.8 * u01(rng);
    const std::array<double, 2> a = {-(p1 + p2), p1 * p2};
    const std::array<double, 2> b = {0.01 + u01(rng), -0.9 + 1.8 * u01(rng)};
    const double zeta = 0.2 + 1.5 * u01(rng), wn = 0.5 + 10 * u01(rng), Ts = 0.01 + 0.09 * u01(rng);
    if (wn * Ts > 2.5) continue;
    const auto d = desired_polynomial(zeta, wn, Ts);
    const auto r = design_pole_placement<2>(a, b, d, 1e-12);
    if (!r.ok) continue;  // near cancellation: refused, checked below
    const auto cl = closed_loop<2>(a, b, r.controller);
    REQUIRE(cl.size() == 5);
    double scale = 1.0;
    for (double c : cl) scale = std::max(scale, std::abs(c));
    INFO("trial " << trial);
    CHECK(std::abs(cl[0] - 1.0) < 1e-9 * scale);
    CHECK(std::abs(cl[1] - d[0]) < 1e-9 * scale);
    CHECK(std::abs(cl[2] - d[1]) < 1e-9 * scale);
    CHECK(std::abs(cl[3]) < 1e-9 * scale);
    CHECK(std::abs(cl[4]) < 1e-9 * scale);
    ++checked;
  }
  CHECK(checked > 400);
}

TEST_CASE("closed-loop pole locations to 1e-9 on the paper motor (distinct poles)") {
  const DiscreteModel m = zoh_transfer_function(MotorParams{}, 0.05);
  const std::array<double, 2> a = {m.den[1], m.den[2]};
  const std::array<double, 2> b = {m.num[1], m.num[2]};
  for (double zeta : {0.5, 0.9, 1.5}) {
    for (double wn : {1.0, 4.0, 8.0}) {
      const auto d = desired_polynomial(zeta, wn, 0.05);
      const auto r = design_pole_placement<2>(a, b, d, 1e-9);
      REQUIRE(r.ok);
      auto roots = poly_roots_z(closed_loop<2>(a, b, r.controller));
      std::vector<C> desired = poly_roots_z({1.0, d[0], d[1]});
      int at_origin = 0;
      for (const auto& z : roots) {
        if (std::abs(z) < 1e-6) {
          ++at_origin;
          continue;
        }
        double nearest = 1e9;
        for (const auto& w : desired) nearest = std::min(nearest, std::abs(z - w));
        CHECK(nearest < 1e-9);
      }
      CHECK(at_origin == 2);
    }
  }
}

TEST_CASE("closed form eq 22 with the corrected r equals the matrix solve") {
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  for (int trial = 0; trial < 200; ++trial) {
    const std::array<double, 2> a = {-1.5 + 0.4 * u(rng), 0.6 + 0.3 * u(rng)};
    const std::array<double, 2> b = {0.05 + 0.04 * u(rng), 0.04 + 0.03 * u(rng)};
    const auto d = desired_polynomial(0.7 + 0.3 * u(rng), 3.0 + 2.0 * u(rng), 0.05);
    const auto r = design_pole_placement<2>(a, b, d, 0.0);
    const auto cf = design_pole_placement_closed_form(a[0], a[1], b[0], b[1], d[0], d[1]);
    CHECK(cf[0] == doctest::Approx(r.controller.beta[0]).epsilon(1e-9));
    CHECK(cf[1] == doctest::Approx(r.controller.beta[1]).epsilon(1e-9));
    CHECK(cf[2] == doctest::Approx(r.controller.beta[2]).epsilon(1e-9));
    CHECK(cf[3] == doctest::Approx(r.controller.alpha[0]).epsilon(1e-9));
  }
}

TEST_CASE("the paper's misprinted equations give an unstable loop") {
  const DiscreteModel m = zoh_transfer_function(MotorParams{}, 0.05);
  const double a1 = m.den[1], a2 = m.den[2], b1 = m.num[1], b2 = m.num[2];
  const auto d = desired_polynomial(1.0, 2.0, 0.05);

  // Printed eq 21: right-hand side [d1 + 1 - b1, d2 + b1 - b2, b2, 0].
  Eigen::Matrix4d S;
  S << b1, 0, 0, 1, b2, b1, 0, a1 - 1, 0, b2, b1, a2 - a1, 0, 0, b2, -a2;
  const Eigen::Vector4d misprinted = S.partialPivLu().solve(Eigen::Vector4d(d[0] + 1 - b1, d[1] + b1 - b2, b2, 0));
  ControllerCoefficients<2> c;
  c.beta = {misprinted(0), misprinted(1), misprinted(2)};
  c.alpha = {misprinted(3)};
  CHECK(spectral_radius(closed_loop<2>({a1, a2}, {b1, b2}, c)) > 1.0);

  // Printed eq 22: r = (b1 + b2)(a1 b1 b2 + a2 b1^2 + b2^2), the sign of a1 b1 b2 wrong.
  const double s = a2 * ((b1 + b2) * (a1 * b2 - a2 * b1) + b2 * (b1 * d[1] - b2 * d[0] - b2));
  const double r_printed = (b1 + b2) * (a1 * b1 * b2 + a2 * b1 * b1 + b2 * b2);
  const double beta2 = -s / r_printed, alpha = beta2 * b2 / a2;
  c.beta = {(d[0] + 1 - a1 - alpha) / b1, a2 / b2 - beta2 * (b1 / b2 - a1 / a2 + 1), beta2};
  c.alpha = {alpha};
  CHECK(spectral_radius(closed_loop<2>({a1, a2}, {b1, b2}, c)) > 1.0);

  // While the corrected design on the same model is stable with the desired poles.
  const auto good = design_pole_placement<2>({a1, a2}, {b1, b2}, d, 1e-9);
  CHECK(spectral_radius(closed_loop<2>({a1, a2}, {b1, b2}, good.controller)) == doctest::Approx(std::exp(-0.1)));
}

TEST_CASE("order 3: the Sylvester solve places the poles for the full ZOH model") {
  std::mt19937 rng(11);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  for (int trial = 0; trial < 200; ++trial) {
    MotorParams motor;
    motor.La = 0.56e-3 * std::pow(10.0, 2 * u(rng));  // up to 56 mH: a visible electrical pole
    motor.Jm = 0.0019 * std::pow(10.0, u(rng) - 0.5);
    const double Ts = 0.005 + 0.05 * u(rng);
    const DiscreteModel m = zoh_transfer_function(motor, Ts);
    const std::array<double, 3> a = {m.den[1], m.den[2], m.den[3]};
    const std::array<double, 3> b = {m.num[1], m.num[2], m.num[3]};
    const auto d = desired_polynomial(0.6 + 0.6 * u(rng), 1.0 + 5 * u(rng), Ts);
    const auto r = design_pole_placement<3>(a, b, d, 1e-14);
    if (!r.ok) continue;
    const auto cl = closed_loop<3>(a, b, r.controller);
    REQUIRE(cl.size() == 7);
    double scale = 1.0;
    for (double c : cl) scale = std::max(scale, std::abs(c));
    INFO("trial " << trial << " rcond " << r.rcond);
    CHECK(std::abs(cl[1] - d[0]) < 1e-9 * scale);
    CHECK(std::abs(cl[2] - d[1]) < 1e-9 * scale);
    for (int k = 3; k < 7; ++k) CHECK(std::abs(cl[k]) < 1e-9 * scale);
  }
}

TEST_CASE("conditioning guard refuses a pole-zero cancellation and b = 0") {
  const auto d = desired_polynomial(1.0, 2.0, 0.05);
  // B with a zero at z = 0.8, A with a pole at z = 0.8: the resultant vanishes.
  const std::array<double, 2> a = {-1.8, 0.8};  // poles 1 and 0.8
  const std::array<double, 2> b = {0.05, -0.04};  // zero at 0.8
  const auto cancel = design_pole_placement<2>(a, b, d, 1e-9);
  CHECK_FALSE(cancel.ok);
  CHECK(cancel.rcond < 1e-12);
  const auto zero = design_pole_placement<2>(a, {0.0, 0.0}, d, 1e-9);
  CHECK_FALSE(zero.ok);
  // A nearby but distinct zero is accepted.
  const auto near = design_pole_placement<2>(a, {0.05, -0.03}, d, 1e-9);
  CHECK(near.ok);
  CHECK(near.rcond > 1e-6);
}

TEST_CASE("pole-placement validation") {
  PolePlacementConfig c;
  c.zeta = 0.0;
  CHECK(c.validate(0.05)->field == "pole_placement.zeta");
  c.zeta = 5e-324;  // once accepted: a loop that never settles
  CHECK(c.validate(0.05)->field == "pole_placement.zeta");
  c.zeta = 0.099;
  CHECK(c.validate(0.05)->field == "pole_placement.zeta");
  c.zeta = 0.1;
  CHECK_FALSE(c.validate(0.05));
  c = PolePlacementConfig{};
  c.wn = 0.0;
  CHECK(c.validate(0.05)->field == "pole_placement.wn");
  c.wn = 5e-324;
  CHECK(c.validate(0.05)->field == "pole_placement.wn");
  c.wn = 0.1;
  CHECK_FALSE(c.validate(0.05));
  c.wn = 70.0;  // above pi / 0.05 = 62.8
  CHECK(c.validate(0.05)->field == "pole_placement.wn");
  CHECK_FALSE(c.validate(0.01));
  c = PolePlacementConfig{};
  c.min_rcond = -1;
  CHECK(c.validate(0.05)->field == "pole_placement.min_rcond");
  c = PolePlacementConfig{};
  for (double bad : {-0.1, 0.95, 1.0, std::nan("")}) {
    c.observer_pole = bad;
    CHECK(c.validate(0.05)->field == "pole_placement.observer_pole");
  }
  c.observer_pole = 0.9;
  CHECK_FALSE(c.validate(0.05));
}

namespace {

/// (1 - p z^-1)^k by the binomial theorem: an independent expansion of the observer polynomial.
std::vector<double> binomial_power(double p, int k) {
  std::vector<double> out(static_cast<std::size_t>(k) + 1);
  double choose = 1.0;
  for (int i = 0; i <= k; ++i) {
    out[static_cast<std::size_t>(i)] = choose * std::pow(-p, i);
    choose = choose * (k - i) / (i + 1);
  }
  return out;
}

template <int N>
void check_observer_design(const std::array<double, N>& a, const std::array<double, N>& b, double zeta, double wn,
                           double Ts, double p) {
  const auto d = desired_polynomial(zeta, wn, Ts);
  const auto r = design_pole_placement<N>(a, b, d, 1e-14, p);
  if (!r.ok) return;
  const std::vector<double> wanted = poly_multiply({1.0, d[0], d[1]}, binomial_power(p, 2 * N - 2));
  const auto cl = closed_loop<N>(a, b, r.controller);
  REQUIRE(cl.size() == wanted.size());
  double scale = 1.0;
  for (double c : cl) scale = std::max(scale, std::abs(c));
  for (std::size_t k = 0; k < cl.size(); ++k) CHECK(std::abs(cl[k] - wanted[k]) < 1e-9 * scale);
  // The reference filter is t0 Ao with t0 = D(1)/B(1), and T its value at rest, G(1).
  double b_sum = 0.0, g_sum = 0.0, t_sum = 0.0;
  for (double bi : b) b_sum += bi;
  for (double g : r.controller.beta) g_sum += g;
  const std::vector<double> ao = binomial_power(p, 2 * N - 2);
  const double t0 = (1.0 + d[0] + d[1]) / b_sum;
  for (int k = 0; k < 2 * N - 1; ++k) {
    CHECK(r.controller.t[k] == doctest::Approx(t0 * ao[static_cast<std::size_t>(k)]).epsilon(1e-12).scale(std::abs(t0)));
    t_sum += r.controller.t[k];
  }
  CHECK(r.controller.T == doctest::Approx(t_sum).epsilon(1e-12));
  CHECK(r.controller.T == doctest::Approx(g_sum).epsilon(1e-8));
}

}  // namespace

TEST_CASE("observer pole: the closed loop is D (1 - p z^-1)^(2N - 2), orders 2 and 3, random sweep") {
  std::mt19937 rng(23);
  std::uniform_real_distribution<double> u01(0.0, 1.0);
  for (int trial = 0; trial < 300; ++trial) {
    INFO("trial " << trial);
    const double p = 0.9 * u01(rng);
    const double p1 = 0.2 + 1.0 * u01(rng), p2 = -0.9 + 1.8 * u01(rng);
    const double zeta = 0.3 + 1.2 * u01(rng), wn = 0.5 + 8 * u01(rng), Ts = 0.01 + 0.09 * u01(rng);
    if (wn * Ts > 2.5) continue;
    check_observer_design<2>({-(p1 + p2), p1 * p2}, {0.01 + u01(rng), -0.9 + 1.8 * u01(rng)}, zeta, wn, Ts, p);
    MotorParams motor;
    motor.La = 0.56e-3 * std::pow(10.0, 2 * u01(rng));
    const DiscreteModel m = zoh_transfer_function(motor, Ts);
    check_observer_design<3>({m.den[1], m.den[2], m.den[3]}, {m.num[1], m.num[2], m.num[3]}, zeta, wn, Ts, p);
  }
}

TEST_CASE("observer pole 0 is the paper's design to the bit") {
  const auto d = desired_polynomial(0.9, 4.0, 0.05);
  const auto paper = design_pole_placement<2>(kEq13a, kEq13b, d, 1e-9);
  const auto zero = design_pole_placement<2>(kEq13a, kEq13b, d, 1e-9, 0.0);
  CHECK(paper.controller.beta == zero.controller.beta);
  CHECK(paper.controller.alpha == zero.controller.alpha);
  CHECK(paper.controller.T == (1.0 + d[0] + d[1]) / (kEq13b[0] + kEq13b[1]));
  CHECK(zero.controller.t[0] == zero.controller.T);
  CHECK(zero.controller.t[1] == 0.0);
  CHECK(zero.controller.t[2] == 0.0);
}

TEST_CASE("observer pole: the controller's gain at the Nyquist frequency falls as the pole moves in") {
  // What the controller puts on the motor per radian of sample-to-sample sensor noise:
  // |G(-1) / (2 F(-1))|. On the eq-13 model, zeta 0.9, wn 4: 49 V/rad at the origin (the paper).
  const auto d = desired_polynomial(0.9, 4.0, 0.05);
  const auto nyquist_gain = [&](double p) {
    const auto c = design_pole_placement<2>(kEq13a, kEq13b, d, 1e-9, p).controller;
    return std::abs((c.beta[0] - c.beta[1] + c.beta[2]) / (2.0 * (1.0 - c.alpha[0])));
  };
  CHECK(nyquist_gain(0.0) == doctest::Approx(49.15).epsilon(1e-3));
  double previous = nyquist_gain(0.0);
  for (double p : {0.1, 0.3, 0.5, 0.7, 0.9}) {
    CAPTURE(p);
    CHECK(nyquist_gain(p) < previous);
    previous = nyquist_gain(p);
  }
  CHECK(nyquist_gain(0.5) == doctest::Approx(7.005).epsilon(1e-3));
}

namespace {

/// The closed loop's unit step by its transfer function, Acl y = num r, num = B G (paper form)
/// or B T(z^-1) (two-dof): the polynomial route, independent of designed_step_overshoot's
/// simulation of plant and law.
template <int N>
double overshoot_by_transfer_function(const std::array<double, N>& a, const std::array<double, N>& b,
                                      const ControllerCoefficients<N>& c, ControllerForm form, int samples,
                                      std::vector<double>* response = nullptr) {
  std::vector<double> B = {0.0}, G, T;
  for (int k = 0; k < N; ++k) B.push_back(b[k]);
  for (int k = 0; k <= N; ++k) G.push_back(c.beta[k]);
  bool filtered = false;
  for (int k = 1; k < 2 * N - 1; ++k) filtered = filtered || c.t[k] != 0.0;
  if (filtered) {
    T.assign(c.t.begin(), c.t.end());
  } else {
    T = {c.T};
  }
  const std::vector<double> den = closed_loop<N>(a, b, c);
  const std::vector<double> num = poly_multiply(B, form == ControllerForm::paper ? G : T);
  std::vector<double> y(static_cast<std::size_t>(samples), 0.0);
  double peak = 0.0;
  for (int n = 0; n < samples; ++n) {
    double v = 0.0;
    for (std::size_t k = 0; k < num.size() && static_cast<int>(k) <= n; ++k) v += num[k];  // r = 1 from n = 0
    for (std::size_t k = 1; k < den.size() && static_cast<int>(k) <= n; ++k) v -= den[k] * y[n - k];
    y[n] = v / den[0];
    peak = std::max(peak, y[n]);
  }
  if (response != nullptr) *response = y;
  return std::max(0.0, peak - 1.0);
}

}  // namespace

TEST_CASE("the designed step response, sample by sample, is the closed loop's transfer function's") {
  for (const auto form : {ControllerForm::paper, ControllerForm::two_dof}) {
    for (double observer : {0.0, 0.5}) {
      const auto r = design_pole_placement<2>(kEq13a, kEq13b, desired_polynomial(0.7, 3.0, 0.05), 1e-12, observer);
      REQUIRE(r.ok);
      std::vector<double> simulated(300), by_polynomials;
      const double overshoot = designed_step_response<2>(kEq13a, kEq13b, r.controller, form, 300, simulated.data());
      overshoot_by_transfer_function<2>(kEq13a, kEq13b, r.controller, form, 300, &by_polynomials);
      double peak = 0.0;
      for (std::size_t n = 0; n < simulated.size(); ++n) {
        CHECK(std::abs(simulated[n] - by_polynomials[n]) < 1e-9);
        peak = std::max(peak, simulated[n]);
      }
      CHECK(overshoot == doctest::Approx(std::max(0.0, peak - 1.0)));
      CHECK(std::abs(simulated.back() - 1.0) < 1e-6);  // integral action: no steady error
    }
  }
  // A diverging response is NaN from the sample it leaves +-1e6.
  ControllerCoefficients<2> wild;
  wild.beta = {-50.0, 0.0, 0.0};
  std::vector<double> y(400);
  CHECK(std::isinf(designed_step_response<2>(kEq13a, kEq13b, wild, ControllerForm::paper, 400, y.data())));
  CHECK(std::isnan(y.back()));
}

TEST_CASE("the designed step's overshoot: plant and law simulated agree with the closed loop's transfer function") {
  const MotorParams motor;
  for (const auto form : {ControllerForm::paper, ControllerForm::two_dof}) {
    for (double zeta : {0.5, 0.9, 1.5}) {
      for (double wn : {2.0, 8.0}) {
        for (double observer : {0.0, 0.5}) {
          CAPTURE(static_cast<int>(form));
          CAPTURE(zeta);
          CAPTURE(wn);
          CAPTURE(observer);
          const auto d = desired_polynomial(zeta, wn, 0.05);
          const auto r2 = design_pole_placement<2>(kEq13a, kEq13b, d, 1e-12, observer);
          REQUIRE(r2.ok);
          const double simulated = designed_step_overshoot<2>(kEq13a, kEq13b, r2.controller, form, 400);
          const double by_polynomials = overshoot_by_transfer_function<2>(kEq13a, kEq13b, r2.controller, form, 400);
          CHECK(std::abs(simulated - by_polynomials) <= 1e-9 * by_polynomials + 1e-12);
          // Order 3 on the exact ZOH model at 10 ms.
          const DiscreteModel m = zoh_transfer_function(motor, 0.01);
          const std::array<double, 3> a3 = {m.den[1], m.den[2], m.den[3]}, b3 = {m.num[1], m.num[2], m.num[3]};
          const auto r3 = design_pole_placement<3>(a3, b3, desired_polynomial(zeta, wn, 0.01), 1e-15, observer);
          REQUIRE(r3.ok);
          // Order 3 at 10 ms is poorly conditioned (a3 is tiny): the two routes' rounding differs more.
          const double by_polynomials3 = overshoot_by_transfer_function<3>(a3, b3, r3.controller, form, 2000);
          CHECK(std::abs(designed_step_overshoot<3>(a3, b3, r3.controller, form, 2000) - by_polynomials3) <=
                1e-6 * by_polynomials3 + 1e-10);
        }
      }
    }
  }
  // The two-dof form places the response's poles and no zeros of its own: zeta 0.9 overshoots
  // about the continuous 0.15 % (the plant's sampling zero adds a little). The paper form's
  // zeros at Ts 0.1 s, zeta 0.5, wn 8: 79.2 %, what the simulator measured on the exact model
  // (an adversarial session), where the poles alone say 16.3 %.
  const auto d = desired_polynomial(0.9, 4.0, 0.05);
  const auto r = design_pole_placement<2>(kEq13a, kEq13b, d, 1e-12);
  CHECK(designed_step_overshoot<2>(kEq13a, kEq13b, r.controller, ControllerForm::two_dof, 400) ==
        doctest::Approx(0.0015).epsilon(0.5));
  const DiscreteModel slow = zoh_transfer_function(motor, 0.1);
  const std::array<double, 2> a = {slow.den[1], slow.den[2]}, b = {slow.num[1], slow.num[2]};
  const auto paper = design_pole_placement<2>(a, b, desired_polynomial(0.5, 8.0, 0.1), 1e-12);
  CHECK(designed_step_overshoot<2>(a, b, paper.controller, ControllerForm::paper, 100) == doctest::Approx(0.792).epsilon(0.01));
  // A loop the design leaves unstable diverges: infinity.
  ControllerCoefficients<2> unstable = r.controller;
  for (double& beta : unstable.beta) beta *= -1.0;
  CHECK(std::isinf(designed_step_overshoot<2>(kEq13a, kEq13b, unstable, ControllerForm::paper, 2000)));
}
