#pragma once
// The plant of `selftune run`, stepped in lock-step virtual time: the built-in simulator or
// an external child process (drivers/external), behind one interface so that the runner
// knows neither.

#include <atomic>
#include <memory>
#include <optional>
#include <string>

#include "core/motor.hpp"
#include "drivers/driver.hpp"
#include "server/experiment.hpp"

namespace selftune {

class BatchPlant {
 public:
  virtual ~BatchPlant() = default;
  BatchPlant() = default;
  BatchPlant(const BatchPlant&) = delete;
  BatchPlant& operator=(const BatchPlant&) = delete;

  /// The measurement at the current sample, rad.
  virtual Reading measure() = 0;
  /// Holds u (V) for one sample period: the plant moves on to the next sample.
  virtual IoStatus advance(double u) = 0;
  /// The voltage the plant applied for the last advance(), when it is known (Driver::applied_voltage).
  [[nodiscard]] virtual std::optional<double> applied_voltage() const { return std::nullopt; }
  /// A plant command ({"plant": {...}} event). The experiment parser accepts them only for
  /// the simulator; other plants ignore them.
  virtual void set_parameters(const SimPlantSettings& /*plant*/) {}
  /// The exact ZOH model of the plant now, when it is known (the simulator's).
  [[nodiscard]] virtual std::optional<DiscreteModel> true_model() const { return std::nullopt; }
  /// The angle the sensor looks at, without its imperfections (noise, bias, quantization, dead
  /// band), at the current sample, when it is known (the simulator's).
  [[nodiscard]] virtual std::optional<double> true_angle() const { return std::nullopt; }
  /// Ends the plant (an external child is stopped and reaped). Returns what made the last
  /// measure() or advance() fail, one line with how the child ended, or "" if none failed.
  virtual std::string finish() { return ""; }
};

/// The experiment's plant: the simulator, or its plant.external child, started (which throws
/// DriverError when it cannot start or never prints y(0)).
/// `stop_signal` (may be null): a non-zero value ends an external plant's wait for y(0).
std::unique_ptr<BatchPlant> make_batch_plant(const Experiment& experiment, const std::atomic<int>* stop_signal = nullptr);

}  // namespace selftune
