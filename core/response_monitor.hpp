#pragma once
// Performance monitoring of the adaptive loop (docs/algorithms.md section 8): does the running
// loop still behave like its design? A step's overshoot far beyond the designed one, or an
// oscillation that does not die out, says the model the controller was designed from is no
// longer the plant (a changed inertia, a load, a stale estimate). Real-time safe.

#include <algorithm>
#include <cmath>
#include <cstdint>

#include "core/sample.hpp"

namespace selftune {

class ResponseMonitor {
 public:
  /// Overshoot allowed beyond the designed one, as a fraction of the step.
  static constexpr double kOvershootMargin = 0.25;
  /// The peak ratio of successive half-cycles above which the loop rings too long: at least
  /// kRingRatio, and above the designed ratio (the overshoot, 0.0015 at zeta 0.9) with margin.
  /// 0.35 is the ratio of zeta 0.32; the design at 0.9 rings at 0.0015, a stale model with five
  /// times the inertia at 0.5.
  static constexpr double kRingRatio = 0.35;
  static double ring_ratio(double zeta) { return std::max(kRingRatio, 0.2 + 2.0 * designed_overshoot(zeta)); }
  /// The noise level's multiple that the band is at least, and how long an overshoot must
  /// last (noise spikes do not).
  static constexpr double kNoiseBands = 4.0;
  static constexpr double kPersistSeconds = 0.1;
  /// How long after a setpoint change an overshoot counts, in designed settling times.
  static constexpr double kOvershootSettlings = 3.0;

  explicit ResponseMonitor(double period_s) : period_s_(period_s) {}

  /// Forget everything: the adaptive controller is not running, or has just started.
  void reset() {
    have_setpoint_ = false;
    step_size_ = 0.0;
    side_ = 0;
    half_cycles_ = 0;
    peak_ = 0.0;
    overshoot_samples_ = 0;
  }

  /// Every sample: setpoint r, reading y (rad), whether the adaptive controller ran it
  /// (`adaptive`; otherwise only the noise is tracked and the rest forgotten), the design's
  /// damping `zeta` and `band` (supervisor.oscillation_band, rad; 0 turns the monitor off).
  /// Returns what it found at this sample; the caller acts on it.
  MonitorVerdict check(double r, double y, bool adaptive, double zeta, double wn, double band) {
    // The noise is learnt only from errors within the band, so that the loop's own ringing
    // (at the Nyquist rate a stale model can alternate sample by sample) is not taken for noise
    // and does not widen the band past itself.
    const bool quiet = std::isfinite(r) && std::abs(r - y) <= std::max(band, kNoiseBands * noise_std());
    track_noise(y, quiet);
    if (!adaptive) {
      reset();
      return MonitorVerdict::ok;
    }
    if (!(band > 0.0) || !std::isfinite(y) || !std::isfinite(r)) return MonitorVerdict::ok;
    const double e = r - y;
    const double effective_band = std::max(band, kNoiseBands * noise_std());
    if (!have_setpoint_ || r != setpoint_) {  // a new step (not the monitor's start): its size, a fresh count
      step_size_ = have_setpoint_ ? std::abs(e) : 0.0;
      step_sign_ = e > 0.0 ? 1 : -1;
      step_samples_ = 0;
      have_setpoint_ = true;
      setpoint_ = r;
      side_ = 0;
      half_cycles_ = 0;
      peak_ = 0.0;
      overshoot_samples_ = 0;
    }
    // The overshoot: the error past the setpoint, against the step, while the step's response
    // lasts (kOvershootSettlings designed settling times, 4 / (zeta wn)); a load later is no overshoot.
    const double response_time = kOvershootSettlings * 4.0 / (std::max(zeta, 0.1) * wn);
    if (static_cast<double>(step_samples_++) * period_s_ > response_time) step_size_ = 0.0;
    if (step_size_ > 2.0 * effective_band) {
      const double overshoot = -e * step_sign_;
      const double allowed = effective_band + (designed_overshoot(zeta) + kOvershootMargin) * step_size_;
      overshoot_samples_ = overshoot > allowed ? overshoot_samples_ + 1 : 0;
      const auto persist = std::max<std::int64_t>(3, std::llround(kPersistSeconds / period_s_));
      if (overshoot_samples_ >= persist) {
        step_size_ = 0.0;  // once per step
        return MonitorVerdict::overshoot;
      }
    }
    // Half-cycles of the error beyond +-band: the peak of each one that ended.
    const int side = e > effective_band ? 1 : (e < -effective_band ? -1 : 0);
    if (side != 0) {
      if (side == -side_) {
        for (int k = 0; k < 3; ++k) peaks_[k] = peaks_[k + 1];
        peaks_[3] = peak_;
        ++half_cycles_;
        peak_ = 0.0;
      }
      side_ = side;
      peak_ = std::max(peak_, std::abs(e));
    }
    // Ringing far longer than designed: three successive half-cycle peaks each at least
    // ring_ratio(zeta) of the one before (the design's own ratio is its overshoot).
    const double ratio = ring_ratio(zeta);
    if (half_cycles_ >= 4 && peaks_[1] >= ratio * peaks_[0] && peaks_[2] >= ratio * peaks_[1] &&
        peaks_[3] >= ratio * peaks_[2]) {
      half_cycles_ = 0;
      return MonitorVerdict::oscillation;
    }
    return MonitorVerdict::ok;
  }

  /// The continuous second-order overshoot for damping zeta (0 at zeta >= 1).
  static double designed_overshoot(double zeta) {
    return zeta < 1.0 ? std::exp(-M_PI * zeta / std::sqrt(1.0 - zeta * zeta)) : 0.0;
  }

  /// The reading's noise, rad: from third differences (which a constant acceleration does not
  /// reach; white noise's has variance 20 s^2), averaged over about 2 s of quiet samples.
  [[nodiscard]] double noise_std() const { return std::sqrt(noise_variance_); }

 private:
  void track_noise(double y, bool update) {
    if (!std::isfinite(y)) return;
    if (readings_ >= 3 && update) {
      const double third = y - 3.0 * last_[2] + 3.0 * last_[1] - last_[0];
      const double window = std::max(20.0, 2.0 / period_s_);
      noise_variance_ += (third * third / 20.0 - noise_variance_) / window;
    }
    last_[0] = last_[1];
    last_[1] = last_[2];
    last_[2] = y;
    ++readings_;
  }

  double period_s_;
  bool have_setpoint_ = false;
  double setpoint_ = 0.0;
  double step_size_ = 0.0;  ///< |r - y| when the setpoint last changed, rad; 0 once judged
  int step_sign_ = 1;
  std::int64_t step_samples_ = 0;  ///< samples since the setpoint changed
  std::int64_t overshoot_samples_ = 0;
  int side_ = 0;            ///< the error's side of the band: +1, -1, 0 (not yet out)
  double peak_ = 0.0;       ///< the largest |e| of the current half-cycle
  double peaks_[4] = {0.0, 0.0, 0.0, 0.0};  ///< the last four half-cycles' peaks, oldest first
  int half_cycles_ = 0;
  double last_[3] = {0.0, 0.0, 0.0};
  std::int64_t readings_ = 0;
  double noise_variance_ = 0.0;
};

}  // namespace selftune
