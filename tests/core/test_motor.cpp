// ZOH discretization against the table in docs/algorithms.md and an independent closed form.
#include <doctest/doctest.h>

#include <complex>
#include <random>

#include "core/motor.hpp"

using namespace selftune;
using C = std::complex<double>;

namespace {

/// Independent ZOH by partial fractions: G(z) = (1 - z^-1) Z{G(s)/s}, with
/// G(s)/s = K / (s^2 (s - p2)(s - p3)) = A/s^2 + B/s + C2/(s - p2) + C3/(s - p3) and
/// Z{1/s^2} = Ts z/(z-1)^2, Z{1/s} = z/(z-1), Z{1/(s-p)} = z/(z - e^(p Ts)).
/// Returns num = [0, b1, b2, b3] and den = [1, a1, a2, a3]. No matrix exponential involved.
struct ClosedForm {
  std::array<double, 4> num, den;
};

ClosedForm zoh_by_partial_fractions(const MotorParams& m, double Ts) {
  // In long double: the partial fractions cancel heavily at short Ts (terms of order 1 sum to
  // b coefficients of order 1e-5), so the reference needs the extra 11 bits to be a reference.
  using L = long double;
  using LC = std::complex<long double>;
  const L a = L(m.La) * m.Jm, b = L(m.Ra) * m.Jm + L(m.Bm) * m.La, c = L(m.Kb) * m.Km + L(m.Ra) * m.Bm;
  const LC root = std::sqrt(LC(b * b - 4 * a * c));
  const LC p2 = (-b + root) / (2 * a), p3 = (-b - root) / (2 * a);
  const L K = m.Km / a;
  const LC A = K / (p2 * p3);
  const LC C2 = K / (p2 * p2 * (p2 - p3));
  const LC C3 = K / (p3 * p3 * (p3 - p2));
  const LC B = -(C2 + C3);
  const LC z2 = std::exp(p2 * L(Ts)), z3 = std::exp(p3 * L(Ts));
  // G(z) = A Ts/(z-1) + B + C2 (z-1)/(z-z2) + C3 (z-1)/(z-z3), over (z-1)(z-z2)(z-z3).
  using Poly = std::array<LC, 4>;  // coefficients of z^3 .. z^0
  auto mul = [](const Poly& p, LC r) {  // p(z) (z - r); p has degree <= 2
    Poly out{};
    for (int i = 0; i < 3; ++i) {
      out[i] += p[i + 1];
      out[i + 1] -= r * p[i + 1];
    }
    return out;
  };
  const Poly one = {0.0L, 0.0L, 0.0L, 1.0L};
  const LC u(1.0L);
  Poly numerator{};
  auto add = [&numerator](const Poly& p, LC k) {
    for (int i = 0; i < 4; ++i) numerator[i] += k * p[i];
  };
  add(mul(mul(one, z2), z3), A * L(Ts));
  add(mul(mul(mul(one, u), z2), z3), B);
  add(mul(mul(mul(one, u), u), z3), C2);
  add(mul(mul(mul(one, u), u), z2), C3);
  const Poly denominator = mul(mul(mul(one, u), z2), z3);
  ClosedForm out;
  for (int i = 0; i < 4; ++i) {
    out.num[i] = static_cast<double>(numerator[i].real());  // the z^3 terms cancel: strictly proper
    out.den[i] = static_cast<double>(denominator[i].real());
  }
  return out;
}

double max_abs(const std::array<double, 4>& p) {
  double m = 0;
  for (double x : p) m = std::max(m, std::abs(x));
  return m;
}

void check_against_closed_form(const MotorParams& motor, double Ts) {
  const DiscreteModel model = zoh_transfer_function(motor, Ts);
  const ClosedForm ref = zoh_by_partial_fractions(motor, Ts);
  const double num_scale = max_abs(ref.num), den_scale = max_abs(ref.den);
  INFO("Ts = " << Ts << " La = " << motor.La << " Jm = " << motor.Jm);
  for (int i = 0; i < 4; ++i) {
    CHECK(std::abs(model.num[i] - ref.num[i]) <= 1e-9 * num_scale);
    CHECK(std::abs(model.den[i] - ref.den[i]) <= 1e-9 * den_scale);
  }
}

}  // namespace

TEST_CASE("ZOH of the paper motor matches the docs/algorithms.md table") {
  const DiscreteModel m = zoh_transfer_function(MotorParams{}, 0.05);
  CHECK(m.num[0] == 0.0);
  CHECK(m.num[1] == doctest::Approx(0.0447534977).epsilon(1e-9));
  CHECK(m.num[2] == doctest::Approx(0.0430363059).epsilon(1e-9));
  CHECK(m.num[3] == doctest::Approx(5.44067618e-6).epsilon(1e-8));
  CHECK(m.den[0] == 1.0);
  CHECK(m.den[1] == doctest::Approx(-1.80563538).epsilon(1e-8));
  CHECK(m.den[2] == doctest::Approx(0.80563538).epsilon(1e-8));
  // The electrical pole sits at z = exp(-2406.8 * 0.05): a3 is about -4e-53, not 0.
  CHECK(m.den[3] < 0.0);
  CHECK(std::abs(m.den[3]) == doctest::Approx(4.394938e-53).epsilon(1e-6));
  // The integrator: a1 + a2 + a3 = -1 (a pole at z = 1 exactly).
  CHECK(m.den[1] + m.den[2] + m.den[3] == doctest::Approx(-1.0).epsilon(1e-15));
}

TEST_CASE("continuous and discrete poles of the paper motor") {
  const DiscreteModel m = zoh_transfer_function(MotorParams{}, 0.05);
  CHECK(m.continuous_poles[0] == C(0.0));
  CHECK(m.continuous_poles[1].real() == doctest::Approx(-4.32248).epsilon(1e-6));
  CHECK(m.continuous_poles[2].real() == doctest::Approx(-2406.81).epsilon(1e-6));
  CHECK(m.discrete_poles[0] == C(1.0));
  CHECK(m.discrete_poles[1].real() == doctest::Approx(std::exp(-4.32248050556777 * 0.05)).epsilon(1e-12));
  // The product of the poles is the characteristic root sum: -b/a of the quadratic.
  const MotorParams p;
  const double sum = (m.continuous_poles[1] + m.continuous_poles[2]).real();
  CHECK(sum == doctest::Approx(-(p.Ra * p.Jm + p.Bm * p.La) / (p.La * p.Jm)).epsilon(1e-14));
}

TEST_CASE("ZOH agrees with the partial-fraction closed form for any Ts") {
  for (double Ts : {0.0005, 0.001, 0.005, 0.01, 0.05, 0.2, 1.0}) check_against_closed_form(MotorParams{}, Ts);
}

TEST_CASE("ZOH agrees with the closed form on random motors, real and complex electrical poles") {
  std::mt19937 rng(12345);
  std::uniform_real_distribution<double> log_u(-1.0, 1.0);
  int complex_cases = 0;
  for (int trial = 0; trial < 200; ++trial) {
    MotorParams m;
    m.La = 0.56e-3 * std::pow(10.0, 2.0 * log_u(rng));  // 5.6 uH .. 56 mH
    m.Ra = 1.35 * std::pow(10.0, log_u(rng));
    m.Jm = 0.0019 * std::pow(10.0, log_u(rng));
    m.Bm = 0.000792 * std::pow(10.0, log_u(rng));
    m.Kb = 0.1 * std::pow(10.0, log_u(rng));
    m.Km = m.Kb;
    const double Ts = 0.01 * std::pow(10.0, log_u(rng));
    const auto poles = motor_continuous_poles(m);
    if (poles[1].imag() != 0.0) ++complex_cases;
    check_against_closed_form(m, Ts);
  }
  CHECK(complex_cases > 10);  // the sweep covers underdamped electrical dynamics too
}

TEST_CASE("discrete state space reproduces the continuous step response") {
  // Independent check of Ad, Bd: integrate the ODE with classical RK4 at a fine step.
  const MotorParams m;
  const double Ts = 0.05;
  const auto d = discretize_zoh(m, Ts);
  const auto ss = motor_state_space(m);
  Eigen::Vector3d x_exact = Eigen::Vector3d::Zero(), x_rk = Eigen::Vector3d::Zero();
  const double u = 1.0, load = 0.002;
  const int substeps = 20000;  // h = 2.5 us, well below the electrical time constant 0.4 ms
  const double h = Ts / substeps;
  auto f = [&](const Eigen::Vector3d& x) { return Eigen::Vector3d(ss.A * x + ss.B_voltage * u + ss.B_load * load); };
  for (int k = 0; k < 10; ++k) {
    x_exact = d.Ad * x_exact + d.Bd * u + d.Ed * load;
    for (int i = 0; i < substeps; ++i) {
      const Eigen::Vector3d k1 = f(x_rk), k2 = f(x_rk + 0.5 * h * k1), k3 = f(x_rk + 0.5 * h * k2), k4 = f(x_rk + h * k3);
      x_rk += h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4);
    }
    for (int i = 0; i < 3; ++i) CHECK(x_exact(i) == doctest::Approx(x_rk(i)).epsilon(1e-9));
  }
}

TEST_CASE("motor validation names the field") {
  MotorParams m;
  m.Jm = -1;
  auto e = m.validate("plant.motor.");
  REQUIRE(e);
  CHECK(e->field == "plant.motor.Jm");
  m = MotorParams{};
  m.La = std::nan("");
  REQUIRE(m.validate());
  CHECK(m.validate()->field == "La");
  m = MotorParams{};
  m.Bm = 0.0;  // frictionless is allowed
  CHECK_FALSE(m.validate());
  m.Bm = -1e-9;
  CHECK(m.validate()->field == "Bm");
}
