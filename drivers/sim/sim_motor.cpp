#include "drivers/sim/sim_motor.hpp"

#include <algorithm>
#include <cmath>

namespace selftune {

std::optional<ValidationError> SimPlantSettings::validate(const std::string& prefix) const {
  if (auto e = motor.validate(prefix + "motor.")) return e;
  if (auto e = detail::check_range(prefix + "noise_std", noise_std, 0.0, 1e3, true, true)) return e;
  if (auto e = detail::check_range(prefix + "quantization", quantization, 0.0, 1e3, true, true)) return e;
  // y / q overflows for a subnormal step (5e-324 gave an infinite reading when fuzzing).
  if (quantization != 0.0 && quantization < 1e-12) {
    return ValidationError{prefix + "quantization", prefix + "quantization " + detail::format_value(quantization) +
                                                        " must be 0 (off) or at least 1e-12 rad"};
  }
  if (auto e = detail::check_range(prefix + "voltage_limit", voltage_limit, 0.0, 1e3, false, true)) return e;
  if (auto e = detail::check_range(prefix + "load_torque", load_torque, -1e3, 1e3, true, true)) return e;
  if (auto e = detail::check_range(prefix + "initial_angle", initial_angle, -1e4, 1e4, true, true)) return e;
  return std::nullopt;
}

SimMotor::SimMotor(const SimPlantSettings& settings, double sample_time)
    : settings_(settings), Ts_(sample_time), plant_(discretize_zoh(settings.motor, sample_time)),
      rng_(settings.seed) {
  x_(0) = settings.initial_angle;
}

double SimMotor::read() {
  double y = x_(0);
  if (settings_.noise_std > 0.0) y += settings_.noise_std * noise_(rng_);
  if (settings_.quantization > 0.0) y = settings_.quantization * std::round(y / settings_.quantization);
  return y;
}

void SimMotor::write(double u) {
  const double limit = settings_.voltage_limit;
  const double applied = std::isfinite(u) ? std::clamp(u, -limit, limit) : 0.0;
  x_ = plant_.Ad * x_ + plant_.Bd * applied + plant_.Ed * settings_.load_torque;
}

void SimMotor::set_parameters(const SimPlantSettings& settings) {
  const bool new_motor = settings.motor.La != settings_.motor.La || settings.motor.Ra != settings_.motor.Ra ||
                         settings.motor.Jm != settings_.motor.Jm || settings.motor.Bm != settings_.motor.Bm ||
                         settings.motor.Kb != settings_.motor.Kb || settings.motor.Km != settings_.motor.Km;
  if (new_motor) {
    const DiscreteStateSpace next = discretize_zoh(settings.motor, Ts_);
    // Callers validate first (validate_discretization); this keeps a NaN plant out regardless.
    if (!(next.Ad.allFinite() && next.Bd.allFinite() && next.Ed.allFinite())) return;
    plant_ = next;
  }
  if (settings.seed != settings_.seed) rng_.seed(settings.seed);
  settings_ = settings;
}

}  // namespace selftune
