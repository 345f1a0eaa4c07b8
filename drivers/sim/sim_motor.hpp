#pragma once
// The simulated motor: the true third-order plant of eq 1 (never the ARX model), exact
// between samples under a zero-order hold, with sensor noise, ADC quantization, an
// actuator voltage limit and a load torque.

#include <Eigen/Core>

#include <cstdint>
#include <optional>
#include <random>
#include <string>

#include "core/motor.hpp"
#include "core/validation.hpp"

namespace selftune {

struct SimPlantSettings {
  MotorParams motor;
  double noise_std = 0.0;       ///< white Gaussian sensor noise, rad
  std::uint64_t seed = 1;       ///< noise generator seed
  double quantization = 0.0;    ///< ADC step, rad (0: none)
  double voltage_limit = 10.0;  ///< actuator saturation, V
  double load_torque = 0.0;     ///< constant load opposing the motor, N m
  double initial_angle = 0.0;   ///< rad

  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix = "plant.") const;
};

/// Real-time safe except configure() and set_parameters(), which recompute the matrix exponential.
class SimMotor {
 public:
  SimMotor(const SimPlantSettings& settings, double sample_time);

  /// The sensor reading at the current sample: true angle + noise, quantized. Real-time safe.
  double read();
  /// Holds voltage u (V, clipped to the actuator limit) for one sample period and advances
  /// the exact discrete state. Real-time safe.
  void write(double u);

  /// Changes the plant while it runs (for example Jm or the load); the state carries over.
  void set_parameters(const SimPlantSettings& settings);

  [[nodiscard]] const SimPlantSettings& settings() const { return settings_; }
  [[nodiscard]] double sample_time() const { return Ts_; }
  [[nodiscard]] double angle() const { return x_(0); }
  [[nodiscard]] double speed() const { return x_(1); }
  [[nodiscard]] double current() const { return x_(2); }
  /// The exact ZOH transfer function of the current plant.
  [[nodiscard]] DiscreteModel true_model() const { return zoh_transfer_function(settings_.motor, Ts_); }

 private:
  SimPlantSettings settings_;
  double Ts_;
  DiscreteStateSpace plant_;
  Eigen::Vector3d x_ = Eigen::Vector3d::Zero();
  std::mt19937_64 rng_;
  std::normal_distribution<double> noise_{0.0, 1.0};
};

}  // namespace selftune
