#include "drivers/driver.hpp"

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

}  // namespace selftune
