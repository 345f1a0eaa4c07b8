#include "core/motor.hpp"

#include <unsupported/Eigen/MatrixFunctions>

#include <cmath>

namespace selftune {

std::optional<ValidationError> MotorParams::validate(const std::string& prefix) const {
  // Wide but bounded: beyond these no servo exists, and the matrix exponential of such a model
  // overflows (Kb = 1e30 and La = 5e-324 gave NaN plants when fuzzing).
  for (const auto& [name, value] : {std::pair{"La", La}, {"Ra", Ra}, {"Jm", Jm}, {"Kb", Kb}, {"Km", Km}}) {
    if (auto error = detail::check_range(prefix + name, value, 1e-9, 1e4, true, true)) return error;
  }
  if (auto error = detail::check_range(prefix + "Bm", Bm, 0.0, 1e4, true, true)) return error;
  return std::nullopt;
}

std::optional<ValidationError> validate_discretization(const MotorParams& motor, double Ts, const std::string& prefix) {
  const DiscreteStateSpace d = discretize_zoh(motor, Ts);
  if (d.Ad.allFinite() && d.Bd.allFinite() && d.Ed.allFinite()) return std::nullopt;
  return ValidationError{prefix + "La", prefix.substr(0, prefix.size() - 1) + " cannot be simulated at Ts = " +
                                            detail::format_value(Ts) + " s: its discretization is not finite"};
}

MotorStateSpace motor_state_space(const MotorParams& m) {
  MotorStateSpace ss;
  // d(angle) = speed; Jm d(speed) = Km i - Bm speed - TL; La d(i) = -Ra i - Kb speed + e.
  ss.A << 0.0, 1.0, 0.0,
          0.0, -m.Bm / m.Jm, m.Km / m.Jm,
          0.0, -m.Kb / m.La, -m.Ra / m.La;
  ss.B_voltage << 0.0, 0.0, 1.0 / m.La;
  ss.B_load << 0.0, -1.0 / m.Jm, 0.0;
  return ss;
}

std::array<std::complex<double>, 3> motor_continuous_poles(const MotorParams& m) {
  using C = std::complex<double>;
  const double a = m.La * m.Jm;
  const double b = m.Ra * m.Jm + m.Bm * m.La;
  const double c = m.Kb * m.Km + m.Ra * m.Bm;
  const double disc = b * b - 4.0 * a * c;
  std::array<C, 3> poles{C(0.0)};
  if (disc >= 0.0) {
    // The numerically stable pair of formulas: no cancellation between -b and sqrt(disc).
    const double q = -0.5 * (b + std::sqrt(disc));
    const double fast = q / a;
    const double slow = c / q;
    poles[1] = C(slow);
    poles[2] = C(fast);
  } else {
    const double re = -b / (2.0 * a);
    const double im = std::sqrt(-disc) / (2.0 * a);
    poles[1] = C(re, im);
    poles[2] = C(re, -im);
  }
  return poles;
}

DiscreteStateSpace discretize_zoh(const MotorParams& motor, double Ts) {
  const MotorStateSpace ss = motor_state_space(motor);
  Eigen::Matrix<double, 5, 5> augmented = Eigen::Matrix<double, 5, 5>::Zero();
  augmented.topLeftCorner<3, 3>() = ss.A;
  augmented.block<3, 1>(0, 3) = ss.B_voltage;
  augmented.block<3, 1>(0, 4) = ss.B_load;
  const Eigen::Matrix<double, 5, 5> phi = (augmented * Ts).exp();
  return {phi.topLeftCorner<3, 3>(), phi.block<3, 1>(0, 3), phi.block<3, 1>(0, 4)};
}

DiscreteModel zoh_transfer_function(const MotorParams& motor, double Ts) {
  using C = std::complex<double>;
  DiscreteModel model;
  model.Ts = Ts;
  model.continuous_poles = motor_continuous_poles(motor);
  for (int i = 0; i < 3; ++i) model.discrete_poles[i] = std::exp(model.continuous_poles[i] * Ts);

  // (z - z0)(z - z1)(z - z2) expanded; the pair is real or conjugate, so the result is real.
  const C z0 = model.discrete_poles[0], z1 = model.discrete_poles[1], z2 = model.discrete_poles[2];
  const double a1 = -(z0 + z1 + z2).real();
  const double a2 = (z0 * z1 + z0 * z2 + z1 * z2).real();
  const double a3 = -(z0 * z1 * z2).real();
  model.den = {1.0, a1, a2, a3};

  // Markov parameters h_k = C Ad^(k-1) Bd give the numerator of C (zI - Ad)^-1 Bd.
  const DiscreteStateSpace d = discretize_zoh(motor, Ts);
  const Eigen::Vector3d AB = d.Ad * d.Bd;
  const Eigen::Vector3d AAB = d.Ad * AB;
  const double h1 = d.Bd(0), h2 = AB(0), h3 = AAB(0);
  model.num = {0.0, h1, h2 + a1 * h1, h3 + a1 * h2 + a2 * h1};
  return model;
}

}  // namespace selftune
