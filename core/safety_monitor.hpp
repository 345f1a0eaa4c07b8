#pragma once
// The safety checks of every sample (docs/algorithms.md section 8): soft position limits, the
// largest believable speed and the stuck sensor of SafetyConfig, and the fault latch they share.
// One implementation for the server's real-time thread and the headless runner, so that
// `selftune run` faults where `selftune serve` would.

#include <Eigen/Core>
#include <Eigen/LU>

#include <algorithm>
#include <cmath>
#include <cstdint>

#include "core/noise_estimate.hpp"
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
    // About 2 s, at least 50 samples: the runaway check's run may be short.
    reading_noise_.push(y, true, std::max(50.0, 2.0 / period_s_));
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

  /// The runaway check (docs/algorithms.md section 8): over a run of samples from a saturated
  /// one (r - y of one sign, the setpoint free to move, the output at one limit on at least
  /// kRunawayLimitShare of them: under sensor noise the controller's output dips off the limit
  /// every few samples, and a run of saturated samples only would never last), the least-squares parabola
  /// of the position away from the setpoint's side, -sign(r - y) y = c0 + c1 t + c2 t^2 (|r - y|
  /// less a constant at one setpoint). It faults when the run has lasted runaway_after (and
  /// kRunawayMinSamples), c2 > 0 by kRunawayConfidence standard errors (twice that before the
  /// reading's noise has kRunawayMinReadings third differences) (the motor accelerates
  /// away), the fit rose by more than kRunawayGrowth and is still rising. Under a saturated
  /// output of the right sign the motor decelerates, c2 < 0, however slowly; a reversed plant, a
  /// wrong-sign controller or an overpowering load accelerates it, and the evidence grows with
  /// the run, so a slow plant is caught later rather than never. The noise is the run's third
  /// differences of that position (core/noise_estimate.hpp).
  bool check_runaway(const Sample& s, double runaway_after) {
    const double error = s.r - y_;
    const int error_sign = error > 0.0 ? 1 : -1;
    const bool high = s.saturated && s.u > 0.0, low = s.saturated && s.u < 0.0;
    const std::int64_t at_limit = std::max(runaway_at_high_ + high, runaway_at_low_ + low);
    const bool continues = runaway_samples_ > 0 && error != 0.0 && error_sign == runaway_error_sign_ &&
                           static_cast<double>(at_limit) >= kRunawayLimitShare * static_cast<double>(runaway_samples_ + 1);
    if (!continues) {
      runaway_samples_ = 0;
      runaway_at_high_ = 0;
      runaway_at_low_ = 0;
      runaway_sums_.setZero();
      runaway_moments_.setZero();
      runaway_differences_.reset();
      runaway_third_differences_ = 0.0;
      if (!(high || low) || error == 0.0) return false;  // a run starts at a saturated sample
    }
    runaway_at_high_ += high;
    runaway_at_low_ += low;
    runaway_error_sign_ = error_sign;
    // The position away from the setpoint's side: |r - y| less a constant while r holds, and
    // still the motor's own motion while r moves (a trajectory), so the run survives setpoint
    // changes that keep the error's sign.
    const double size = -static_cast<double>(error_sign) * y_;
    if (const double third = runaway_differences_.push(size); std::isfinite(third)) {
      runaway_third_differences_ += third * third;
    }
    // Time in units of runaway_after from the run's start keeps the normal equations scaled.
    const double t = static_cast<double>(runaway_samples_) * period_s_ / runaway_after;
    const Eigen::Vector3d x(1.0, t, t * t);
    runaway_moments_ += x * x.transpose();
    runaway_sums_ += x * size;
    ++runaway_samples_;
    if (runaway_samples_ < kRunawayMinSamples || t < 1.0) return false;
    const Eigen::Matrix3d inverse = runaway_moments_.inverse();
    const Eigen::Vector3d c = inverse * runaway_sums_;
    // The run's own estimate, or the reading's over a longer past if larger: a few samples'
    // third differences can come out far below the truth.
    const double noise_variance =
        std::max(runaway_third_differences_ / (ThirdDifference::kWhiteNoiseGain * static_cast<double>(runaway_samples_ - 3)),
                 reading_noise_.variance());
    const double c2_error = std::sqrt(noise_variance * inverse(2, 2));
    // Before kRunawayMinReadings the noise can come out at half the truth: twice the confidence.
    const double confidence = (reading_noise_.learnt() < kRunawayMinReadings ? 2.0 : 1.0) * kRunawayConfidence;
    const bool accelerating = c(2) > confidence * c2_error;
    const bool rising = c(1) + 2.0 * c(2) * t > 0.0;
    const bool grew = c(1) * t + c(2) * t * t > SafetyConfig::kRunawayGrowth;
    return accelerating && rising && grew;
  }

  static constexpr std::int64_t kRunawayMinSamples = 12;
  /// Third differences of the reading before its noise estimate is trusted: below ~50 it can
  /// come out at half the truth, and a 5-error test then passes noise.
  static constexpr std::int64_t kRunawayMinReadings = 50;
  static constexpr double kRunawayConfidence = 5.0;
  static constexpr double kRunawayLimitShare = 0.6;

  double period_s_;
  FaultReason reason_ = FaultReason::none;
  double y_ = NAN;       ///< this sample's reading, between the two checks
  double last_y_ = NAN;  ///< the last good reading, for the jump and stuck checks
  std::int64_t stuck_samples_ = 0;
  // The runaway check's run of saturated samples of one output sign and error sign.
  std::int64_t runaway_samples_ = 0;
  Eigen::Matrix3d runaway_moments_ = Eigen::Matrix3d::Zero();  ///< sum of x x', x = (1, t, t^2)
  Eigen::Vector3d runaway_sums_ = Eigen::Vector3d::Zero();     ///< sum of x |r - y|
  ThirdDifference runaway_differences_;     ///< of the run's |r - y|
  double runaway_third_differences_ = 0.0;  ///< sum of their squares, rad^2
  NoiseEstimate reading_noise_;
  std::int64_t runaway_at_high_ = 0;  ///< the run's samples saturated at the upper limit
  std::int64_t runaway_at_low_ = 0;   ///< ... at the lower limit
  int runaway_error_sign_ = 0;
  std::uint32_t missed_since_last_y_ = 0;
  std::uint32_t faults_entered_ = 0;
};

}  // namespace selftune
