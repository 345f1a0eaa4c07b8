#pragma once
// DC motor model (paper eq 1) and its exact zero-order-hold discretization.

#include <Eigen/Core>

#include <array>
#include <complex>
#include <optional>
#include <string>

#include "core/validation.hpp"

namespace selftune {

/// Armature-controlled DC motor, paper eq 1. SI units.
struct MotorParams {
  double La = 0.56e-3;   ///< armature inductance, H
  double Ra = 1.35;      ///< armature resistance, ohm
  double Jm = 0.0019;    ///< rotor inertia, kg m^2
  double Bm = 0.000792;  ///< viscous friction, N m s/rad
  double Kb = 0.10;      ///< back-EMF constant, V s/rad
  double Km = 0.1;       ///< torque constant, N m/A

  /// Every parameter must be finite and > 0 (Bm may be 0).
  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix = "") const;
};

/// Continuous-time state space of the motor with states [angle rad, speed rad/s, current A],
/// inputs [voltage V, load torque N m] and output angle.
struct MotorStateSpace {
  Eigen::Matrix3d A;
  Eigen::Vector3d B_voltage;
  Eigen::Vector3d B_load;  ///< load torque opposes the motor torque
};

MotorStateSpace motor_state_space(const MotorParams& motor);

/// The three continuous poles (rad/s): 0 and the two roots of
/// La Jm s^2 + (Ra Jm + Bm La) s + (Kb Km + Ra Bm), ordered slow to fast.
std::array<std::complex<double>, 3> motor_continuous_poles(const MotorParams& motor);

/// Exact ZOH discretization of the state space: x(k+1) = Ad x(k) + Bd u(k) + Ed TL(k).
struct DiscreteStateSpace {
  Eigen::Matrix3d Ad;
  Eigen::Vector3d Bd;
  Eigen::Vector3d Ed;
};

/// Matrix exponential of the augmented matrix [[A B E],[0 0 0]] Ts (Pade with
/// scaling and squaring). Not real-time safe in general: call it between samples.
DiscreteStateSpace discretize_zoh(const MotorParams& motor, double Ts);

/// Fails if the exact discretization at Ts is not finite (a motor too stiff to simulate).
/// Not real-time safe (matrix exponential).
std::optional<ValidationError> validate_discretization(const MotorParams& motor, double Ts,
                                                       const std::string& prefix = "plant.motor.");

/// Discrete transfer function from voltage to angle, paper eq 2:
/// (b1 z^-1 + b2 z^-2 + b3 z^-3) / (1 + a1 z^-1 + a2 z^-2 + a3 z^-3).
struct DiscreteModel {
  double Ts = 0.05;
  std::array<double, 4> num{};  ///< [0, b1, b2, b3]
  std::array<double, 4> den{};  ///< [1, a1, a2, a3]
  std::array<std::complex<double>, 3> continuous_poles{};
  std::array<std::complex<double>, 3> discrete_poles{};
};

/// The exact ZOH transfer function of eq 1 at sample time Ts (s). The denominator comes
/// from the discrete poles exp(p Ts), which keeps the electrical pole's tiny a3 exact; the
/// numerator from the Markov parameters C Ad^k Bd of the matrix exponential.
DiscreteModel zoh_transfer_function(const MotorParams& motor, double Ts);

}  // namespace selftune
