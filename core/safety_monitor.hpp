#pragma once
// The safety checks of every sample (docs/algorithms.md section 8): soft position limits, the
// largest believable speed and the stuck sensor of SafetyConfig, and the fault latch they share.
// One implementation for the server's real-time thread and the headless runner, so that
// `selftune run` faults where `selftune serve` would.

#include <algorithm>
#include <cmath>
#include <cstdint>

#include "core/sample.hpp"
#include "core/settings.hpp"

namespace selftune {

/// Why the loop is in its fault state (output at 0 V until the fault is cleared).
enum class FaultReason : std::uint8_t {
  none,
  sensor_read,     ///< the driver's read failed or was out of range
  actuator_write,  ///< the driver's write failed
  overrun,         ///< the loop missed several deadlines in a row
  soft_limit,      ///< the position left [safety.position_min, safety.position_max]
  sensor_jump,     ///< the reading jumped faster than safety.max_rate
  sensor_stuck,    ///< saturated output, unchanging reading: stuck sensor or stalled motor
  plant_sign,      ///< identification confirms a DC gain of the sign opposite to supervisor.gain_sign
  runaway,         ///< the motor accelerated away under a saturated output (safety.runaway_after)
};

const char* to_string(FaultReason reason);

/// Checks each reading and each output against SafetyConfig and latches the first fault,
/// whichever check or caller found it, until clear(). Once per sample, in this order:
///   check_reading(y)          before the loop's step; in fault, step with hold_off (0 V)
///   check_output(sample)      after the step; true: a stuck, plant-sign or runaway fault
///                             holds this same sample at 0 V
///   add_missed_periods(k)     when deadlines passed after the sample (the server only)
/// Faults only the caller can see (a failed write, overruns) go through trip(). Real-time safe:
/// no allocation, no I/O; the config is passed in every sample because commands change it.
class SafetyMonitor {
 public:
  /// `period_s`: the sample period Ts, s.
  explicit SafetyMonitor(double period_s) : period_s_(period_s) {}

  /// The reading y(n), rad, NaN when the read failed. Returns the fault this reading entered:
  /// sensor_read, soft_limit or sensor_jump, in that order of precedence, or none (also when
  /// the loop was in fault already: the first reason is kept). Real-time safe.
  FaultReason check_reading(double y, const SafetyConfig& config) {
    y_ = y;
    if (!std::isfinite(y)) return enter(FaultReason::sensor_read);
    FaultReason entered = FaultReason::none;
    if (y < config.position_min || y > config.position_max) entered = enter(FaultReason::soft_limit);
    // Real time since the last reading: one period, plus any deadlines missed in between.
    const double elapsed = period_s_ * static_cast<double>(1 + missed_since_last_y_);
    if (config.max_rate > 0.0 && std::isfinite(last_y_) && std::abs(y - last_y_) > config.max_rate * elapsed) {
      if (entered == FaultReason::none) entered = enter(FaultReason::sensor_jump);
    }
    return entered;
  }

  /// After the loop's step on this sample's reading: `s` is the step's sample (its saturated,
  /// plant_sign_contradicted, r and u).
  /// Returns true when the plant-sign, runaway or stuck check entered the fault now; the sample
  /// has not gone out yet, so it goes out at 0 V too. The counts run only while running, so a
  /// fault's held samples never add up to one. Real-time safe.
  bool check_output(const Sample& s, const SafetyConfig& config) {
    const bool saturated = s.saturated;
    bool entered = false;
    if (s.plant_sign_contradicted) entered = enter(FaultReason::plant_sign) != FaultReason::none;
    if (config.runaway_after > 0.0 && !faulted() && std::isfinite(y_) && check_runaway(s, config.runaway_after)) {
      entered = enter(FaultReason::runaway) != FaultReason::none;
    }
    if (config.stuck_after > 0.0 && !faulted()) {
      stuck_samples_ = (saturated && y_ == last_y_) ? stuck_samples_ + 1 : 0;
      if (static_cast<double>(stuck_samples_) * period_s_ >= config.stuck_after) {
        entered = enter(FaultReason::sensor_stuck) != FaultReason::none;
      }
    }
    if (std::isfinite(y_)) {
      last_y_ = y_;
      missed_since_last_y_ = 0;
    }
    return entered;
  }

  /// Deadlines missed after this sample: the next reading may have moved for that many more
  /// periods. Real-time safe.
  void add_missed_periods(std::uint32_t periods) { missed_since_last_y_ += periods; }

  /// A fault the caller found (actuator_write, overrun). False when the loop was in fault
  /// already: the first reason is kept. Real-time safe.
  bool trip(FaultReason reason) { return enter(reason) != FaultReason::none; }

  /// Back to running. Forgets the last reading, so that a jump across the fault is not a new
  /// fault; a cause that persists faults again at the next sample. Real-time safe.
  void clear() {
    reason_ = FaultReason::none;
    stuck_samples_ = 0;
    runaway_segments_ = 0;
    runaway_samples_ = 0;
    last_y_ = NAN;
  }

  [[nodiscard]] bool faulted() const { return reason_ != FaultReason::none; }
  /// The first fault since the last clear(); none while running.
  [[nodiscard]] FaultReason reason() const { return reason_; }
  /// The last finite reading that check_output() took, rad (NaN: none since the start or the
  /// last clear()). Between check_reading() and check_output() it is the one before y(n).
  [[nodiscard]] double last_y() const { return last_y_; }
  /// Faults entered since construction: a fault that comes back in the very sample after its
  /// clear() never shows a running sample, yet is a new fault (the server latches STOP on it).
  [[nodiscard]] std::uint32_t faults_entered() const { return faults_entered_; }

 private:
  FaultReason enter(FaultReason reason) {
    if (faulted()) return FaultReason::none;
    reason_ = reason;
    ++faults_entered_;
    return reason;
  }

  /// The runaway check (docs/algorithms.md section 8). The window runaway_after is cut into
  /// three segments; at the end of each, the mean |r - y| of the last three must rise, and rise
  /// more in the later segment than in the earlier by three standard deviations of the
  /// difference: the motor moves away at a speed that does not fall. Under a saturated output of
  /// the right sign the motor decelerates, so a braking overshoot does not pass; a reversed
  /// plant accelerates towards its top speed from below and does. The noise comes from the
  /// run's third differences of the error, which a constant acceleration does not reach.
  bool check_runaway(const Sample& s, double runaway_after) {
    const double error = s.r - y_;
    const int u_sign = s.u > 0.0 ? 1 : -1;
    const int error_sign = error > 0.0 ? 1 : -1;
    const bool usable = s.saturated && s.u != 0.0 && error != 0.0;
    const bool continues =
        usable && u_sign == runaway_u_sign_ && error_sign == runaway_error_sign_ && s.r == runaway_r_;
    if (!continues) {
      runaway_segments_ = runaway_samples_ = runaway_run_samples_ = 0;
      runaway_sum_ = runaway_third_differences_ = 0.0;
    }
    if (!usable) return false;
    runaway_u_sign_ = u_sign;
    runaway_error_sign_ = error_sign;
    runaway_r_ = s.r;
    const double size = std::abs(error);
    if (runaway_run_samples_ >= 3) {
      const double third = size - 3.0 * runaway_last_[2] + 3.0 * runaway_last_[1] - runaway_last_[0];
      runaway_third_differences_ += third * third;
    }
    runaway_last_[0] = runaway_last_[1];
    runaway_last_[1] = runaway_last_[2];
    runaway_last_[2] = size;
    ++runaway_run_samples_;
    runaway_sum_ += size;
    const auto segment = std::max<std::int64_t>(1, std::llround(runaway_after / (3.0 * period_s_)));
    if (++runaway_samples_ < segment) return false;
    runaway_means_[0] = runaway_means_[1];
    runaway_means_[1] = runaway_means_[2];
    runaway_means_[2] = runaway_sum_ / static_cast<double>(segment);
    runaway_samples_ = 0;
    runaway_sum_ = 0.0;
    if (++runaway_segments_ < 3) return false;
    // A third difference of white noise of variance s^2 has variance 20 s^2; the means' second
    // difference has 6 s^2 / segment.
    const double noise_variance =
        runaway_third_differences_ / (20.0 * static_cast<double>(std::max<std::int64_t>(1, runaway_run_samples_ - 3)));
    const double margin = 3.0 * std::sqrt(6.0 * noise_variance / static_cast<double>(segment));
    const double earlier = runaway_means_[1] - runaway_means_[0];
    const double later = runaway_means_[2] - runaway_means_[1];
    return earlier > 0.0 && later >= earlier + margin && later + earlier > SafetyConfig::kRunawayGrowth;
  }

  double period_s_;
  FaultReason reason_ = FaultReason::none;
  double y_ = NAN;       ///< this sample's reading, between the two checks
  double last_y_ = NAN;  ///< the last good reading, for the jump and stuck checks
  std::int64_t stuck_samples_ = 0;
  // The runaway check's run of saturated samples of one output sign, error sign and setpoint.
  std::int64_t runaway_segments_ = 0;  ///< whole segments in the run
  std::int64_t runaway_samples_ = 0;   ///< samples in the current segment
  std::int64_t runaway_run_samples_ = 0;  ///< samples in the run
  double runaway_sum_ = 0.0;           ///< sum of |r - y| over the segment's, rad
  double runaway_last_[3] = {0.0, 0.0, 0.0};  ///< the run's last three |r - y|, oldest first, rad
  double runaway_third_differences_ = 0.0;    ///< sum of squared third differences of |r - y|, rad^2
  double runaway_means_[3] = {0.0, 0.0, 0.0};  ///< mean |r - y| of the last three segments, oldest first
  int runaway_u_sign_ = 0;
  int runaway_error_sign_ = 0;
  double runaway_r_ = 0.0;
  std::uint32_t missed_since_last_y_ = 0;
  std::uint32_t faults_entered_ = 0;
};

}  // namespace selftune
