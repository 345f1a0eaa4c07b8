#pragma once
// Step-response figures (overshoot, 2 % settling time, steady-state error) computed sample by
// sample, shared by the headless runner and the server's step runs.

#include <algorithm>
#include <cmath>
#include <optional>
#include <vector>

#include "core/sample.hpp"

namespace selftune {

/// Figures of one setpoint step, from the sample the setpoint changed to the next change.
struct StepFigures {
  double t = 0.0;              ///< s
  double from = 0.0, to = 0.0; ///< rad
  double overshoot_pct = 0.0;  ///< peak beyond `to`, % of the step size
  std::optional<double> settling_time;  ///< s after t until |y - to| stays within 2 % of the step
  double steady_state_error = 0.0;      ///< to - mean(y) over the segment's last second, rad
  /// The sample-to-sample noise of y over the segment's last second, rad: the RMS of its
  /// second difference over sqrt(6), which is the standard deviation of white sensor noise
  /// and leaves out smooth motion (a response still rising), but not what an excitation such
  /// as the PRBS shakes in. An overshoot of a step not well above it means little. NaN with
  /// fewer than three samples.
  double noise = 0.0;
};

/// Step-response figures, accumulated sample by sample for the current setpoint segment.
class StepTracker {
 public:
  StepTracker(double initial_setpoint, double Ts)
      : last_r_(initial_setpoint), Ts_(Ts), tail_(static_cast<std::size_t>(std::max(1.0, std::round(1.0 / Ts)))) {}

  void observe(const Sample& s) {
    if (s.r != last_r_) {
      finish();
      begin(s.t, last_r_, s.r);
      last_r_ = s.r;
    }
    if (!active_) return;
    const double size = current_.to - current_.from;
    const double beyond = (s.y - current_.to) * (size > 0 ? 1.0 : -1.0);
    current_.overshoot_pct = std::max(current_.overshoot_pct, 100.0 * beyond / std::abs(size));
    if (std::abs(s.y - current_.to) > 0.02 * std::abs(size)) {
      last_outside_ = s.t;
      ever_outside_ = true;
    }
    tail_[count_ % tail_.size()] = s.y;
    ++count_;
    last_t_ = s.t;
  }

  void finish() {
    if (!active_) return;
    active_ = false;
    if (!ever_outside_) {
      current_.settling_time = 0.0;
    } else if (last_outside_ < last_t_) {
      current_.settling_time = last_outside_ + Ts_ - current_.t;
    }  // else still outside at the end: not settled
    const std::size_t n = std::min(count_, tail_.size());
    double mean = 0.0;
    for (std::size_t i = 0; i < n; ++i) mean += tail_[i];
    current_.steady_state_error = current_.to - mean / static_cast<double>(n);
    // The tail in time order: it starts at the oldest entry once the ring has wrapped.
    const std::size_t oldest = count_ > tail_.size() ? count_ % tail_.size() : 0;
    auto at = [&](std::size_t i) { return tail_[(oldest + i) % tail_.size()]; };
    double square = 0.0;
    for (std::size_t i = 2; i < n; ++i) {
      const double d2 = at(i) - 2.0 * at(i - 1) + at(i - 2);
      square += d2 * d2;
    }
    current_.noise = n > 2 ? std::sqrt(square / static_cast<double>(n - 2) / 6.0) : std::nan("");  // unknown
    steps_.push_back(current_);
  }

  [[nodiscard]] const std::vector<StepFigures>& steps() const { return steps_; }

 private:
  void begin(double t, double from, double to) {
    active_ = true;
    current_ = StepFigures{t, from, to, 0.0, std::nullopt, 0.0, 0.0};
    count_ = 0;
    ever_outside_ = false;
  }

  double last_r_;
  double Ts_;
  std::vector<double> tail_;  ///< the segment's last second of y, for the steady-state error
  std::size_t count_ = 0;
  bool active_ = false;
  double last_t_ = 0.0;
  StepFigures current_;
  bool ever_outside_ = false;
  double last_outside_ = 0.0;  ///< last time y was outside the 2 % band
  std::vector<StepFigures> steps_;
};

}  // namespace selftune
