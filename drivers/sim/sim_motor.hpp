#pragma once
// The simulated motor: the true third-order plant of eq 1 (never the ARX model), exact
// between samples under a zero-order hold, with sensor noise, ADC quantization, an
// actuator voltage limit and a load torque; and, for a realistic rig, friction, an
// amplifier dead zone, gear backlash, sensor bias and a potentiometer's dead band.

#include <Eigen/Core>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <optional>
#include <random>
#include <string>

#include "core/motor.hpp"
#include "core/validation.hpp"

namespace selftune {

/// Friction beside the motor's viscous Bm, on the motor side of the gear (after Armstrong,
/// Dupont and Canudas de Wit 1994): Coulomb friction at speed, static friction at rest and a
/// Stribeck curve between them, F(w) = coulomb + (static - coulomb) exp(-(w / stribeck_speed)^2).
/// All zero: off.
struct FrictionSettings {
  double coulomb = 0.0;         ///< N m, kinetic friction once moving
  double static_torque = 0.0;   ///< N m, the torque needed to break away from rest; >= coulomb
  double stribeck_speed = 0.1;  ///< rad/s, how fast friction falls from static to Coulomb

  [[nodiscard]] bool on() const { return coulomb > 0.0 || static_torque > 0.0; }
  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix) const;
};

struct SimPlantSettings {
  MotorParams motor;
  double noise_std = 0.0;       ///< white Gaussian sensor noise, rad
  std::uint64_t seed = 1;       ///< noise generator seed
  double quantization = 0.0;    ///< ADC step, rad (0: none)
  double voltage_limit = 10.0;  ///< actuator saturation, V
  double load_torque = 0.0;     ///< constant load opposing the motor, N m
  double initial_angle = 0.0;   ///< rad

  // The rig's nonlinearities, all off by default (the paper's plant is linear).
  FrictionSettings friction;
  double dead_zone = 0.0;         ///< V: the amplifier gives nothing for |u| <= dead_zone, u - sign(u) dead_zone beyond
  double backlash = 0.0;          ///< rad: total play between the motor and the sensed output shaft
  double sensor_bias = 0.0;       ///< rad added to every reading
  double sensor_dead_band = 0.0;  ///< rad: > 0 makes the sensor a one-turn potentiometer with this gap in its track
  double substep = 1e-4;          ///< s: integration step inside a sample when friction or backlash is on

  /// True when the plant needs the substep integration (friction or backlash act within a sample).
  [[nodiscard]] bool substepped() const { return friction.on() || backlash > 0.0; }
  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix = "plant.") const;
};

/// Named plants. "lab-servo": the paper's motor with the nonlinearities of a small geared lab servo
/// (docs/simulator.md gives the figures and their sources).
std::optional<SimPlantSettings> sim_plant_preset(const std::string& name);
/// The names sim_plant_preset knows, for error messages.
const char* sim_plant_preset_names();

/// Real-time safe except configure() and set_parameters(), which recompute the matrix exponential.
///
/// With every nonlinearity off the state advances by the exact ZOH of the sample. With friction or
/// backlash on it advances in substeps of at most `substep` under the exact ZOH of the substep, the
/// friction torque held over each substep as a load (so the stiff electrical pole stays exact and
/// only the friction is approximated), with sticking handled as Karnopp's model does: at zero speed
/// the motor stays at rest while the drive torque is within static friction, and a speed that would
/// cross zero within a substep stops at zero instead (no chattering through zero velocity).
class SimMotor {
 public:
  SimMotor(const SimPlantSettings& settings, double sample_time);

  /// The sensor reading at the current sample: output angle (after backlash), through the
  /// potentiometer's track if there is one, + bias + noise, quantized. Real-time safe.
  double read();
  /// Holds voltage u (V, through the dead zone, clipped to the actuator limit) for one sample
  /// period and advances the state. Real-time safe.
  void write(double u);
  /// The voltage of u that the actuator's saturation lets through, as an input before the dead
  /// zone: clamp(u, +-(voltage_limit + dead_zone)), 0 for a non-finite u. The dead zone is left
  /// in, it belongs to the plant the loop identifies; only the limit is the amplifier's.
  [[nodiscard]] double saturated_input(double u) const {
    if (!std::isfinite(u)) return 0.0;
    const double limit = settings_.voltage_limit + settings_.dead_zone;
    return std::clamp(u, -limit, limit);
  }

  /// Changes the plant while it runs (for example Jm or the load); the state carries over.
  void set_parameters(const SimPlantSettings& settings);

  [[nodiscard]] const SimPlantSettings& settings() const { return settings_; }
  [[nodiscard]] double sample_time() const { return Ts_; }
  /// Motor shaft angle, rad.
  [[nodiscard]] double angle() const { return x_(0); }
  /// The sensed shaft's angle: the motor angle, less the play of the backlash.
  [[nodiscard]] double output_angle() const { return output_; }
  [[nodiscard]] double speed() const { return x_(1); }
  [[nodiscard]] double current() const { return x_(2); }
  /// True while static friction holds the motor at rest.
  [[nodiscard]] bool stuck() const { return stuck_; }
  /// Substeps per sample: 1 with the exact ZOH.
  [[nodiscard]] int substeps() const { return settings_.substepped() ? plant_.substeps : 1; }
  /// Substeps per sample the settings ask for at sample time Ts.
  static int substeps_for(const SimPlantSettings& settings, double Ts);
  /// The exact ZOH transfer function of the current plant's linear part.
  [[nodiscard]] DiscreteModel true_model() const { return zoh_transfer_function(settings_.motor, Ts_); }

 private:
  struct Discretized {
    DiscreteStateSpace sample;   ///< over one sample
    DiscreteStateSpace substep;  ///< over one substep, when substepped
    int substeps = 1;
  };
  static Discretized discretize(const SimPlantSettings& settings, double Ts);
  void substep(double applied);
  [[nodiscard]] double friction_at(double speed) const;

  SimPlantSettings settings_;
  double Ts_;
  Discretized plant_;
  Eigen::Vector3d x_ = Eigen::Vector3d::Zero();
  double output_ = 0.0;
  bool stuck_ = false;
  std::mt19937_64 rng_;
  std::normal_distribution<double> noise_{0.0, 1.0};
};

}  // namespace selftune
