#pragma once
// The commissioning check: before a controller may close the loop on a new rig, a small,
// short voltage ramp in each direction checks that the position moves, the right way and by
// a plausible amount. It measures the sensor noise at rest and the break-away voltage each
// way (static friction and dead zone) on the way. A reversed sensor or amplifier, a dead
// sensor and a disconnected amplifier each fail it with their own verdict, at a few volts
// for a fraction of a second instead of a controller driving the rig into its stops.
//
// Sequence (times at the configured sample time):
//   rest      rest_s at 0 V: mean and standard deviation of the reading
//   push +    the voltage ramps up at ramp_v_per_s until the reading has moved by the motion
//             threshold (or max_v is reached), then 0 V at once
//   settle    settle_s at 0 V; the distance moved is measured at its end
//   push -    the same downwards
//   settle    and the verdict
// Stepped once per sample by the caller, like the loop; real-time safe.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <optional>
#include <string>

#include "core/validation.hpp"

namespace selftune {

struct CommissioningConfig {
  double rest_s = 1.0;         ///< noise measurement at 0 V, s
  double ramp_v_per_s = 1.0;   ///< how fast the voltage of a push rises, V/s
  double max_v = 3.0;          ///< a push never exceeds this (nor the loop's voltage limit), V
  /// The reading must move by at least this much to count as motion, rad (and by six
  /// standard deviations of the noise at rest, whichever is more).
  double move_rad = 0.02;
  /// Motion beyond this in one push is implausible (a sensor gain far too large, a runaway), rad.
  double max_move_rad = 1.0;
  double settle_s = 0.5;  ///< 0 V after each push, s
  /// The reading's noise at rest above this is a fault: no controller should run on it, rad.
  double max_noise_rad = 0.05;

  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix = "commission.") const {
    if (auto e = detail::check_range(prefix + "rest_s", rest_s, 0.1, 10.0, true, true)) return e;
    if (auto e = detail::check_range(prefix + "ramp_v_per_s", ramp_v_per_s, 0.01, 100.0, true, true)) return e;
    if (auto e = detail::check_range(prefix + "max_v", max_v, 0.01, 24.0, true, true)) return e;
    if (auto e = detail::check_range(prefix + "move_rad", move_rad, 1e-6, 1.0, true, true)) return e;
    if (auto e = detail::check_range(prefix + "max_move_rad", max_move_rad, 1e-6, 100.0, true, true)) return e;
    if (max_move_rad <= move_rad) {
      return ValidationError{prefix + "max_move_rad", prefix + "max_move_rad " + detail::format_value(max_move_rad) +
                                                          " must be larger than move_rad " +
                                                          detail::format_value(move_rad)};
    }
    if (auto e = detail::check_range(prefix + "settle_s", settle_s, 0.05, 10.0, true, true)) return e;
    if (auto e = detail::check_range(prefix + "max_noise_rad", max_noise_rad, 1e-9, 10.0, true, true)) return e;
    return std::nullopt;
  }
};

enum class CommissioningVerdict : std::uint8_t {
  none,         ///< never run
  running,
  passed,       ///< moved both ways, in the expected direction, by a plausible amount
  reversed,     ///< moved the opposite way both times: sensor or amplifier reversed
  dead_sensor,  ///< the reading never changed, not even by noise
  no_motion,    ///< the reading is alive but nothing moved at max_v: amplifier off or disconnected, rig blocked
  one_way,      ///< moved only one way (at an end stop?) or the same way twice
  implausible,  ///< moved too far for a small push: a wrong sensor gain, a runaway
  noisy,        ///< the reading at rest varies by more than max_noise_rad (noise, or still moving)
  aborted,      ///< stopped by a command or a fault
};

inline const char* to_string(CommissioningVerdict v) {
  switch (v) {
    case CommissioningVerdict::none: return "none";
    case CommissioningVerdict::running: return "running";
    case CommissioningVerdict::passed: return "passed";
    case CommissioningVerdict::reversed: return "reversed";
    case CommissioningVerdict::dead_sensor: return "dead_sensor";
    case CommissioningVerdict::no_motion: return "no_motion";
    case CommissioningVerdict::one_way: return "one_way";
    case CommissioningVerdict::implausible: return "implausible";
    case CommissioningVerdict::noisy: return "noisy";
    case CommissioningVerdict::aborted: return "aborted";
  }
  return "?";
}

/// What a check found; plain data (copied through the loop's record ring).
struct CommissioningResult {
  std::uint32_t id = 0;  ///< counts the checks started, from 1: tells one result from the next
  CommissioningVerdict verdict = CommissioningVerdict::none;
  double rest_mean_rad = 0;     ///< the reading at rest
  double noise_rad = 0;         ///< its standard deviation at rest
  double threshold_rad = 0;     ///< the motion threshold used
  double breakaway_pos_v = NAN;  ///< voltage at which the + push moved the reading (NaN: never)
  double breakaway_neg_v = NAN;  ///< the same for the - push (a negative voltage)
  double moved_pos_rad = 0;     ///< displacement from the + push to the end of its settle
  double moved_neg_rad = 0;     ///< the same for the - push
  double max_speed_rad_s = 0;   ///< largest reading change per second seen while pushing
  double duration_s = 0;
};

class CommissioningCheck {
 public:
  /// Starts a check. `expected_sign` is the sign of the plant's gain (supervisor.gain_sign):
  /// +1 means a positive voltage increases the reading. `voltage_limit` caps max_v.
  void start(const CommissioningConfig& config, double Ts, double voltage_limit, int expected_sign) {
    config_ = config;
    Ts_ = Ts;
    max_v_ = std::min(config.max_v, voltage_limit);
    sign_ = expected_sign >= 0 ? 1 : -1;
    result_ = CommissioningResult{};
    result_.id = ++checks_;
    result_.verdict = CommissioningVerdict::running;
    phase_ = Phase::rest;
    phase_samples_ = 0;
    samples_ = 0;
    rest_n_ = 0;
    rest_mean_ = rest_m2_ = 0;
    first_y_ = NAN;
    changed_ = false;
    last_y_ = NAN;
  }

  /// Stops a running check at 0 V (a STOP, a fault).
  void abort() {
    if (running()) finish(CommissioningVerdict::aborted);
  }

  /// One sample: the reading (rad, finite); returns the voltage to hold until the next one.
  /// 0 V whenever the check is not pushing. Real-time safe.
  double step(double y) {
    if (!running()) return 0.0;
    ++samples_;
    if (std::isnan(first_y_)) first_y_ = y;
    if (y != first_y_) changed_ = true;
    if (!std::isnan(last_y_) && pushing()) {
      result_.max_speed_rad_s = std::max(result_.max_speed_rad_s, std::abs(y - last_y_) / Ts_);
    }
    last_y_ = y;
    const double t = static_cast<double>(phase_samples_++) * Ts_;
    switch (phase_) {
      case Phase::rest: {
        // Welford: the mean and variance of the reading at rest.
        ++rest_n_;
        const double d = y - rest_mean_;
        rest_mean_ += d / static_cast<double>(rest_n_);
        rest_m2_ += d * (y - rest_mean_);
        if (t + Ts_ < config_.rest_s) return 0.0;
        result_.rest_mean_rad = rest_mean_;
        result_.noise_rad = rest_n_ > 1 ? std::sqrt(rest_m2_ / static_cast<double>(rest_n_ - 1)) : 0.0;
        result_.threshold_rad = std::max(config_.move_rad, 6.0 * result_.noise_rad);
        if (result_.noise_rad > config_.max_noise_rad) return finish(CommissioningVerdict::noisy);
        return begin_push(Phase::push_pos, y);
      }
      case Phase::push_pos:
      case Phase::push_neg: {
        const double direction = phase_ == Phase::push_pos ? 1.0 : -1.0;
        if (std::abs(y - push_start_y_) > config_.max_move_rad) return finish(CommissioningVerdict::implausible);
        if (std::abs(y - push_start_y_) >= result_.threshold_rad) {
          (phase_ == Phase::push_pos ? result_.breakaway_pos_v : result_.breakaway_neg_v) = push_v_;
          return begin_settle(phase_ == Phase::push_pos ? Phase::settle_pos : Phase::settle_neg);
        }
        push_v_ = direction * std::min(max_v_, config_.ramp_v_per_s * (t + Ts_));
        if (t * config_.ramp_v_per_s > max_v_ + config_.ramp_v_per_s * 0.25) {
          // Held at max_v for a quarter of a second more and still nothing.
          return begin_settle(phase_ == Phase::push_pos ? Phase::settle_pos : Phase::settle_neg);
        }
        return push_v_;
      }
      case Phase::settle_pos:
      case Phase::settle_neg: {
        if (std::abs(y - push_start_y_) > config_.max_move_rad) return finish(CommissioningVerdict::implausible);
        if (t + Ts_ < config_.settle_s) return 0.0;
        const double moved = y - push_start_y_;
        if (phase_ == Phase::settle_pos) {
          result_.moved_pos_rad = moved;
          return begin_push(Phase::push_neg, y);
        }
        result_.moved_neg_rad = moved;
        return finish(judge());
      }
      case Phase::done: break;
    }
    return 0.0;
  }

  [[nodiscard]] bool running() const { return result_.verdict == CommissioningVerdict::running; }
  [[nodiscard]] const CommissioningResult& result() const { return result_; }

 private:
  enum class Phase : std::uint8_t { rest, push_pos, settle_pos, push_neg, settle_neg, done };

  [[nodiscard]] bool pushing() const { return phase_ == Phase::push_pos || phase_ == Phase::push_neg; }

  double begin_push(Phase phase, double y) {
    phase_ = phase;
    phase_samples_ = 0;
    push_start_y_ = y;
    push_v_ = 0.0;
    return 0.0;
  }
  double begin_settle(Phase phase) {
    phase_ = phase;
    phase_samples_ = 1;  // this sample is the first at 0 V
    return 0.0;
  }
  double finish(CommissioningVerdict verdict) {
    phase_ = Phase::done;
    result_.verdict = verdict;
    result_.duration_s = static_cast<double>(samples_) * Ts_;
    return 0.0;
  }

  [[nodiscard]] CommissioningVerdict judge() const {
    const double threshold = result_.threshold_rad;
    const bool moved_pos = std::abs(result_.moved_pos_rad) >= threshold || !std::isnan(result_.breakaway_pos_v);
    const bool moved_neg = std::abs(result_.moved_neg_rad) >= threshold || !std::isnan(result_.breakaway_neg_v);
    if (!moved_pos && !moved_neg) return changed_ ? CommissioningVerdict::no_motion : CommissioningVerdict::dead_sensor;
    if (!moved_pos || !moved_neg) return CommissioningVerdict::one_way;
    const double s = static_cast<double>(sign_);
    const bool pos_right = s * result_.moved_pos_rad > 0, neg_right = s * result_.moved_neg_rad < 0;
    if (pos_right && neg_right) return CommissioningVerdict::passed;
    if (!pos_right && !neg_right) return CommissioningVerdict::reversed;
    return CommissioningVerdict::one_way;  // the same way twice: gravity, a spring, backlash at a stop
  }

  CommissioningConfig config_;
  double Ts_ = 0.05;
  double max_v_ = 0.0;
  int sign_ = 1;
  CommissioningResult result_;
  Phase phase_ = Phase::done;
  std::int64_t phase_samples_ = 0, samples_ = 0;
  std::int64_t rest_n_ = 0;
  double rest_mean_ = 0, rest_m2_ = 0;
  double push_start_y_ = 0, push_v_ = 0;
  double first_y_ = NAN, last_y_ = NAN;
  bool changed_ = false;
  std::uint32_t checks_ = 0;
};

}  // namespace selftune
