#include "drivers/sim/sim_motor.hpp"

#include <algorithm>
#include <cmath>
#include <numbers>

namespace selftune {

namespace {
constexpr double kPi = std::numbers::pi;

/// A subnormal or vanishing value (1e-320) is a mistake, not a setting: 0 turns it off.
std::optional<ValidationError> off_or_at_least(const std::string& field, double value, double least, const char* unit) {
  if (value == 0.0 || value >= least) return std::nullopt;
  return ValidationError{field, field + " " + detail::format_value(value) + " must be 0 (off) or at least " +
                                    detail::format_value(least) + " " + unit};
}
}  // namespace

std::optional<ValidationError> FrictionSettings::validate(const std::string& prefix) const {
  if (auto e = detail::check_range(prefix + "coulomb", coulomb, 0.0, 1e3, true, true)) return e;
  if (auto e = detail::check_range(prefix + "static", static_torque, 0.0, 1e3, true, true)) return e;
  if (static_torque < coulomb) {
    return ValidationError{prefix + "static", prefix + "static " + detail::format_value(static_torque) +
                                                  " must be at least " + prefix + "coulomb " +
                                                  detail::format_value(coulomb) +
                                                  " (breaking away never takes less than keeping moving)"};
  }
  if (auto e = detail::check_range(prefix + "stribeck_speed", stribeck_speed, 1e-6, 1e3, true, true)) return e;
  if (auto e = off_or_at_least(prefix + "coulomb", coulomb, 1e-12, "N m")) return e;
  if (auto e = off_or_at_least(prefix + "static", static_torque, 1e-12, "N m")) return e;
  return std::nullopt;
}

std::optional<ValidationError> SimPlantSettings::validate(const std::string& prefix) const {
  if (auto e = motor.validate(prefix + "motor.")) return e;
  if (auto e = detail::check_range(prefix + "noise_std", noise_std, 0.0, 1e3, true, true)) return e;
  if (auto e = detail::check_range(prefix + "quantization", quantization, 0.0, 1e3, true, true)) return e;
  // y / q overflows for a subnormal step (5e-324 gave an infinite reading when fuzzing).
  if (auto e = off_or_at_least(prefix + "quantization", quantization, 1e-12, "rad")) return e;
  if (auto e = off_or_at_least(prefix + "noise_std", noise_std, 1e-12, "rad")) return e;
  if (auto e = detail::check_range(prefix + "voltage_limit", voltage_limit, 0.0, 1e3, false, true)) return e;
  if (auto e = detail::check_range(prefix + "load_torque", load_torque, -1e3, 1e3, true, true)) return e;
  if (auto e = detail::check_range(prefix + "initial_angle", initial_angle, -1e4, 1e4, true, true)) return e;
  if (auto e = friction.validate(prefix + "friction.")) return e;
  if (auto e = detail::check_range(prefix + "dead_zone", dead_zone, 0.0, 1e3, true, true)) return e;
  if (auto e = detail::check_range(prefix + "backlash", backlash, 0.0, kPi, true, true)) return e;
  if (auto e = detail::check_range(prefix + "sensor_bias", sensor_bias, -1e3, 1e3, true, true)) return e;
  if (auto e = detail::check_range(prefix + "sensor_dead_band", sensor_dead_band, 0.0, kPi, true, false)) return e;
  if (auto e = detail::check_range(prefix + "substep", substep, 1e-5, 0.01, true, true)) return e;
  if (auto e = off_or_at_least(prefix + "dead_zone", dead_zone, 1e-12, "V")) return e;
  if (auto e = off_or_at_least(prefix + "backlash", backlash, 1e-12, "rad")) return e;
  if (auto e = off_or_at_least(prefix + "sensor_dead_band", sensor_dead_band, 1e-12, "rad")) return e;
  if (dead_zone >= voltage_limit) {
    return ValidationError{prefix + "dead_zone", prefix + "dead_zone " + detail::format_value(dead_zone) +
                                                     " V must be below " + prefix + "voltage_limit " +
                                                     detail::format_value(voltage_limit) + " V: the motor could never move"};
  }
  return std::nullopt;
}

std::optional<SimPlantSettings> sim_plant_preset(const std::string& name) {
  if (name == "ideal") return SimPlantSettings{};
  if (name == "lab-servo") {
    // The paper's motor (its figures are a Feedback 33-100) with the nonlinearities typical of
    // such rigs; docs/simulator.md gives the sources. Break-away: dead zone + static friction
    // Ra / Km = 0.1 + 0.03 * 1.35 / 0.1 = 0.505 V at rest.
    SimPlantSettings p;
    p.friction.static_torque = 0.030;  // 0.405 V of stall current
    p.friction.coulomb = 0.023;        // static / 1.3
    p.friction.stribeck_speed = 0.1;
    p.dead_zone = 0.1;
    p.backlash = 1.0 * kPi / 180.0;
    p.noise_std = 0.002;
    p.quantization = 2.0 * kPi / 16384.0;  // a 14-bit converter over the potentiometer's turn
    p.sensor_dead_band = 10.0 * kPi / 180.0;
    return p;
  }
  return std::nullopt;
}

const char* sim_plant_preset_names() { return "ideal or lab-servo"; }

SimMotor::SimMotor(const SimPlantSettings& settings, double sample_time)
    : settings_(settings), Ts_(sample_time), plant_(discretize(settings, sample_time)), rng_(settings.seed) {
  x_(0) = settings.initial_angle;
  output_ = settings.initial_angle;
}

SimMotor::Discretized SimMotor::discretize(const SimPlantSettings& settings, double Ts) {
  Discretized d{discretize_zoh(settings.motor, Ts), {}, 1};
  if (settings.substepped()) {
    d.substeps = substeps_for(settings, Ts);
    d.substep = discretize_zoh(settings.motor, Ts / d.substeps);
  }
  return d;
}

int SimMotor::substeps_for(const SimPlantSettings& settings, double Ts) {
  return std::max(1, static_cast<int>(std::ceil(Ts / settings.substep - 1e-9)));
}

double SimMotor::read() {
  double y = output_;
  if (settings_.sensor_dead_band > 0.0) {
    // One turn of track: the wiper reads the angle within the turn, and in the gap it is off the
    // track; it reads the nearest end there (the rail it last touched, near enough).
    const double end = kPi - 0.5 * settings_.sensor_dead_band;
    y = std::clamp(std::remainder(y, 2.0 * kPi), -end, end);
  }
  if (settings_.sensor_bias != 0.0) y += settings_.sensor_bias;
  if (settings_.noise_std > 0.0) y += settings_.noise_std * noise_(rng_);
  if (settings_.quantization > 0.0) y = settings_.quantization * std::round(y / settings_.quantization);
  return y;
}

void SimMotor::write(double u) {
  double applied = std::isfinite(u) ? u : 0.0;
  const double dead_zone = settings_.dead_zone;
  if (dead_zone > 0.0) applied = std::abs(applied) <= dead_zone ? 0.0 : applied - std::copysign(dead_zone, applied);
  const double limit = settings_.voltage_limit;
  applied = std::clamp(applied, -limit, limit);
  if (!settings_.substepped()) {
    x_ = plant_.sample.Ad * x_ + plant_.sample.Bd * applied + plant_.sample.Ed * settings_.load_torque;
    output_ = x_(0);
    return;
  }
  for (int k = 0; k < plant_.substeps; ++k) substep(applied);
}

double SimMotor::friction_at(double speed) const {
  const FrictionSettings& f = settings_.friction;
  const double ratio = speed / f.stribeck_speed;
  return f.coulomb + (f.static_torque - f.coulomb) * std::exp(-ratio * ratio);
}

void SimMotor::substep(double applied) {
  const double load = settings_.load_torque;
  const double speed_before = x_(1);
  const double angle_before = x_(0);
  // The friction torque, held over the substep as a load opposing the motion.
  double friction = 0.0;
  bool sticking = false;
  if (settings_.friction.on()) {
    if (speed_before == 0.0) {
      const double drive = settings_.motor.Km * x_(2) - load;  // what tries to turn the rotor
      sticking = std::abs(drive) <= settings_.friction.static_torque;
      friction = sticking ? drive : std::copysign(settings_.friction.static_torque, drive);
    } else {
      friction = std::copysign(friction_at(speed_before), speed_before);
    }
  }
  x_ = plant_.substep.Ad * x_ + plant_.substep.Bd * applied + plant_.substep.Ed * (load + friction);
  if (sticking) {
    x_(0) = angle_before;
    x_(1) = 0.0;
  } else if (settings_.friction.on() && speed_before != 0.0 && x_(1) * speed_before <= 0.0) {
    x_(1) = 0.0;  // friction would have reversed within the substep: the rotor stops instead
  }
  stuck_ = sticking;

  // Backlash: the output shaft (massless) is pushed only when the play is taken up.
  const double half = 0.5 * settings_.backlash;
  if (x_(0) - output_ > half) output_ = x_(0) - half;
  else if (x_(0) - output_ < -half) output_ = x_(0) + half;
}

void SimMotor::set_parameters(const SimPlantSettings& settings) {
  const bool new_motor = settings.motor.La != settings_.motor.La || settings.motor.Ra != settings_.motor.Ra ||
                         settings.motor.Jm != settings_.motor.Jm || settings.motor.Bm != settings_.motor.Bm ||
                         settings.motor.Kb != settings_.motor.Kb || settings.motor.Km != settings_.motor.Km;
  const bool new_steps = settings.substepped() != settings_.substepped() || settings.substep != settings_.substep;
  if (new_motor || new_steps) {
    const Discretized next = discretize(settings, Ts_);
    // Callers validate first (validate_discretization); this keeps a NaN plant out regardless.
    const auto finite = [](const DiscreteStateSpace& d) { return d.Ad.allFinite() && d.Bd.allFinite() && d.Ed.allFinite(); };
    if (!finite(next.sample) || (settings.substepped() && !finite(next.substep))) return;
    plant_ = next;
  }
  if (settings.seed != settings_.seed) rng_.seed(settings.seed);
  settings_ = settings;
  if (!settings_.substepped()) output_ = x_(0);
}

}  // namespace selftune
