#include "core/safety_monitor.hpp"

namespace selftune {

const char* to_string(FaultReason reason) {
  switch (reason) {
    case FaultReason::none: return "none";
    case FaultReason::sensor_read: return "sensor_read";
    case FaultReason::actuator_write: return "actuator_write";
    case FaultReason::overrun: return "overrun";
    case FaultReason::soft_limit: return "soft_limit";
    case FaultReason::sensor_jump: return "sensor_jump";
    case FaultReason::sensor_stuck: return "sensor_stuck";
    case FaultReason::plant_sign: return "plant_sign";
    case FaultReason::runaway: return "runaway";
  }
  return "?";
}

}  // namespace selftune
