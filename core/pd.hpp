#pragma once
// Fixed digital PD controller, paper eq 14 (docs/algorithms.md section 5).

#include <optional>
#include <string>

#include "core/validation.hpp"

namespace selftune {

struct PdConfig {
  double kp = 0.5;     ///< proportional gain, V/rad
  double kd = 2.5;     ///< derivative gain, V/rad
  double alpha = 0.1;  ///< pole of the derivative filter, [0, 1)

  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix = "pd.") const {
    if (auto e = detail::check_range(prefix + "kp", kp, -1e4, 1e4, true, true)) return e;
    if (auto e = detail::check_range(prefix + "kd", kd, -1e4, 1e4, true, true)) return e;
    if (auto e = detail::check_range(prefix + "alpha", alpha, 0.0, 1.0, true, false)) return e;
    return std::nullopt;
  }
};

/// C(z) = Kp + Kd (z - 1)/(z - alpha):
/// u(n) = Kp e(n) + v(n), v(n) = alpha v(n-1) + Kd (e(n) - e(n-1)). Real-time safe.
class DigitalPd {
 public:
  explicit DigitalPd(const PdConfig& config = {}) : config_(config) {}

  void set_config(const PdConfig& config) { config_ = config; }
  [[nodiscard]] const PdConfig& config() const { return config_; }

  /// Output for error e (rad) given the previous error, in volts.
  double step(double e, double e_previous) {
    v_ = config_.alpha * v_ + config_.kd * (e - e_previous);
    return config_.kp * e + v_;
  }

  /// Bumpless hand-over: sets the derivative state so that the previous sample's output
  /// would have been u_previous, so the next output continues from it.
  void track(double u_previous, double e_previous) { v_ = u_previous - config_.kp * e_previous; }

  void reset() { v_ = 0.0; }

 private:
  PdConfig config_;
  double v_ = 0.0;  ///< derivative term v(n-1)
};

}  // namespace selftune
