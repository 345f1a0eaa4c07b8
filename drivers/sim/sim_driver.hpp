#pragma once
// The simulator behind the driver interface, for `selftune serve` in real time.

#include <limits>
#include <optional>
#include <string>

#include "drivers/driver.hpp"
#include "drivers/sim/sim_motor.hpp"

namespace selftune {

class SimDriver final : public Driver, public PlantSimulation {
 public:
  SimDriver(const SimPlantSettings& plant, double sample_time) : motor_(plant, sample_time) {}
  ~SimDriver() override { deactivate(); }

  void configure() override {}
  void activate() override {
    active_ = true;
    started_ = false;
  }
  /// Advances the plant by one period under the held voltage (none before the first read),
  /// then measures. Real-time safe.
  Reading read() override {
    if (started_) motor_.write(held_);
    started_ = true;
    switch (sensor_fault_) {
      case SensorFault::none: break;
      case SensorFault::read_error: return {IoStatus::io_error, 0.0};
      case SensorFault::nan: return {IoStatus::ok, std::numeric_limits<double>::quiet_NaN()};
      case SensorFault::stuck: return {IoStatus::ok, stuck_value_};
      case SensorFault::out_of_range: return {IoStatus::out_of_range, 0.0};
    }
    stuck_value_ = motor_.read();
    return {IoStatus::ok, stuck_value_};
  }
  /// Sets the voltage held from now on, like a DAC; repeated writes are harmless. Real-time safe.
  IoStatus write(double volts) override {
    held_ = active_ ? volts : 0.0;
    return IoStatus::ok;
  }
  /// The held voltage through the simulated amplifier's saturation. Real-time safe.
  [[nodiscard]] std::optional<double> applied_voltage() const noexcept override { return motor_.saturated_input(held_); }
  void deactivate() noexcept override {
    active_ = false;
    held_ = 0.0;
  }
  /// Real time passed without a sample (missed deadlines): the plant moves on under the held voltage.
  void hold_for_periods(std::uint32_t periods) override {
    for (std::uint32_t i = 0; i < periods; ++i) motor_.write(held_);
  }

  [[nodiscard]] std::string name() const override { return "sim"; }
  [[nodiscard]] std::string description() const override { return "built-in simulator (exact ZOH of the third-order motor)"; }

  /// Runtime plant change (recomputes the matrix exponential: fixed-size, no allocation).
  void set_plant(const SimPlantSettings& plant) override { motor_.set_parameters(plant); }
  [[nodiscard]] const SimMotor& motor() const { return motor_; }
  /// Real-time safe.
  void set_sensor_fault(SensorFault fault) override { sensor_fault_ = fault; }
  PlantSimulation* simulation() override { return this; }

 private:
  SimMotor motor_;
  bool active_ = false;
  bool started_ = false;
  double held_ = 0.0;
  SensorFault sensor_fault_ = SensorFault::none;
  double stuck_value_ = 0.0;  ///< the last good reading, repeated by a stuck sensor
};

}  // namespace selftune
