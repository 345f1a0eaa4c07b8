#pragma once
// A reading's white-noise level from its third differences, shared by the safety and the
// performance monitors (docs/algorithms.md section 8). Real-time safe.

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace selftune {

/// x(n) - 3 x(n-1) + 3 x(n-2) - x(n-3): zero for any constant acceleration (a motor under a
/// constant torque), so what remains of a smooth motion is its noise. White noise of variance
/// s^2 gives kWhiteNoiseGain s^2 (1 + 9 + 9 + 1).
class ThirdDifference {
 public:
  static constexpr double kWhiteNoiseGain = 20.0;

  /// Feeds x(n); returns its third difference, NaN for the first three values since reset().
  double push(double x) {
    const double third = count_ >= 3 ? x - 3.0 * last_[2] + 3.0 * last_[1] - last_[0] : NAN;
    last_[0] = last_[1];
    last_[1] = last_[2];
    last_[2] = x;
    if (count_ < 3) ++count_;
    return third;
  }

  void reset() { count_ = 0; }

 private:
  double last_[3] = {0.0, 0.0, 0.0};  ///< oldest first
  int count_ = 0;
};

/// The noise variance of a reading, averaged over the last `window` third differences that
/// were learnt: a plain mean until that many, so that the start is not taken for silence, then
/// exponential. With a shorter `attack` window it rises faster than it falls: an envelope that
/// follows a noise that grows.
class NoiseEstimate {
 public:
  /// Feeds the reading y(n) (a NaN is skipped); `learn` says whether this sample's third
  /// difference may count (a caller leaves out what is not noise: a step, the loop's ringing).
  void push(double y, bool learn, double window, double attack = 0.0) {
    if (!std::isfinite(y)) return;
    const double third = differences_.push(y);
    if (!learn || !std::isfinite(third)) return;
    ++learnt_;
    const double sample = third * third / ThirdDifference::kWhiteNoiseGain;
    const double span = attack > 0.0 && sample > variance_ ? std::min(attack, window) : window;
    const double weight = std::min(static_cast<double>(learnt_), std::max(1.0, span));
    variance_ += (sample - variance_) / weight;
  }

  [[nodiscard]] double variance() const { return variance_; }
  [[nodiscard]] double std_dev() const { return std::sqrt(variance_); }
  /// Third differences learnt so far: below about 50 the estimate can be half the truth.
  [[nodiscard]] std::int64_t learnt() const { return learnt_; }

 private:
  ThirdDifference differences_;
  double variance_ = 0.0;
  std::int64_t learnt_ = 0;
};

}  // namespace selftune
