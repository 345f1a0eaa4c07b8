#include "drivers/driver.hpp"

#include "drivers/sim/sim_driver.hpp"

namespace selftune {

const char* to_string(IoStatus status) {
  switch (status) {
    case IoStatus::ok: return "ok";
    case IoStatus::io_error: return "io_error";
    case IoStatus::out_of_range: return "out_of_range";
    case IoStatus::not_finite: return "not_finite";
  }
  return "?";
}

const char* to_string(SensorFault fault) {
  switch (fault) {
    case SensorFault::none: return "none";
    case SensorFault::read_error: return "read_error";
    case SensorFault::nan: return "nan";
    case SensorFault::stuck: return "stuck";
    case SensorFault::out_of_range: return "out_of_range";
  }
  return "?";
}

std::optional<SensorFault> sensor_fault_from_string(const std::string& text) {
  for (SensorFault f : {SensorFault::none, SensorFault::read_error, SensorFault::nan, SensorFault::stuck,
                        SensorFault::out_of_range}) {
    if (text == to_string(f)) return f;
  }
  return std::nullopt;
}

}  // namespace selftune
