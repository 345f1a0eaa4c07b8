#pragma once
// The hardware interface (after ros2_control's hardware_interface): the server's real-time
// thread owns the loop and calls a driver to move samples. Lifecycle:
//   configure()  open the device, look up ranges and calibration   (not real-time; may throw)
//   activate()   start: output at 0 V                              (not real-time; may throw)
//   read()       one measurement, rad                              (real-time safe)
//   write()      one command, V                                    (real-time safe)
//   deactivate() output at 0 V, stop                               (not real-time; never throws)
// Destruction deactivates, so the output is left at 0 V whatever happens.

#include <cstdint>
#include <optional>
#include <string>

#include "core/error.hpp"

namespace selftune {


/// Outcome of a real-time read or write.
enum class IoStatus {
  ok,
  io_error,      ///< the driver call failed (errno-level failure)
  out_of_range,  ///< the converter saturated: the reading is not a number
  not_finite,    ///< the conversion produced NaN or infinity
};

const char* to_string(IoStatus status);

struct Reading {
  IoStatus status = IoStatus::ok;
  double value = 0.0;  ///< rad; meaningful only when status is ok
};

struct SimPlantSettings;

/// Sensor faults the simulator can be told to produce, to test the server's fault handling.
enum class SensorFault { none, read_error, nan, stuck, out_of_range };

const char* to_string(SensorFault fault);
std::optional<SensorFault> sensor_fault_from_string(const std::string& text);

/// What a simulated plant offers beyond reads and writes, for the server's plant and inject
/// commands and its missed deadlines: the loop reaches the simulator through this, never by
/// knowing its class. All real-time safe.
class PlantSimulation {
 public:
  virtual void set_plant(const SimPlantSettings& plant) = 0;
  virtual void set_sensor_fault(SensorFault fault) = 0;
  /// Real time passed without a sample: the plant moves on under the held voltage.
  virtual void hold_for_periods(std::uint32_t periods) = 0;

 protected:
  ~PlantSimulation() = default;
};

class Driver {
 public:
  virtual ~Driver() = default;
  Driver() = default;
  Driver(const Driver&) = delete;
  Driver& operator=(const Driver&) = delete;

  virtual void configure() = 0;
  virtual void activate() = 0;
  /// Real-time safe.
  virtual Reading read() = 0;
  /// Real-time safe. `volts` is the motor voltage the controller wants.
  virtual IoStatus write(double volts) = 0;
  /// The voltage the actuator applied for the last write(), when the driver knows it (the
  /// simulator knows its saturation); none otherwise. The loop identifies from it; without it,
  /// from its own command, and not from samples at its own voltage limit, where an amplifier
  /// that saturates elsewhere would make the command wrong. Real-time safe.
  [[nodiscard]] virtual std::optional<double> applied_voltage() const noexcept { return std::nullopt; }
  /// Puts the output at 0 V. Never throws; safe to call twice.
  virtual void deactivate() noexcept = 0;

  /// The system error (errno) behind the last read or write that failed, 0 if none is known:
  /// ETIME, EACCES, ENODEV tell a fault report more than io_error alone. Real-time safe.
  [[nodiscard]] virtual int last_error() const noexcept { return 0; }

  /// A plant that is a child process (the external driver): its waitpid() status once it has
  /// ended and been reaped, else -1. Real-time safe.
  [[nodiscard]] virtual int exit_status() const noexcept { return -1; }

  /// The simulation behind this driver, or null for hardware (and for an external plant).
  virtual PlantSimulation* simulation() { return nullptr; }

  /// "sim" or "comedi".
  [[nodiscard]] virtual std::string name() const = 0;
  /// One line for the status: device, channels, calibration in use.
  [[nodiscard]] virtual std::string description() const = 0;
};

}  // namespace selftune
