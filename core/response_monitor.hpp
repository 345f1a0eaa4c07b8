#pragma once
// Performance monitoring of the adaptive loop (docs/algorithms.md section 8): does the running
// loop still behave like its design? A step's overshoot far beyond the designed one, or an
// oscillation that does not die out, says the model the controller was designed from is no
// longer the plant (a changed inertia, a load, a stale estimate). Real-time safe.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "core/noise_estimate.hpp"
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
  /// last (noise spikes do not; at least 2 samples, which at 4 deviations noise never is).
  static constexpr double kNoiseBands = 4.0;
  static constexpr double kPersistSeconds = 0.1;
  /// How long after a setpoint change an overshoot counts, in designed settling times.
  static constexpr double kOvershootSettlings = 3.0;

  /// How long the error must stay within the band for the loop to be at rest, in designed
  /// settling times and at least kRestSeconds: only a step from rest is judged by its overshoot
  /// (a setpoint changed while the motor still moves overshoots however good the model), and
  /// only until its response first comes to rest (a load later pushes it, not the model).
  static constexpr double kRestSettlings = 0.1;
  static constexpr double kRestSeconds = 0.1;
  /// Chatter: in a block of kChatterSeconds (at least kChatterMinSamples samples), the output
  /// saturated at the other limit than the last time it saturated at least kChatterShare of the
  /// block's samples and kChatterMinSwitches times. A model whose gain or inertia is off by a
  /// factor of three can leave a loop switching rail to rail at a period of a few samples, the
  /// motor stuck far from the setpoint with its error never crossing it; a step braking at the
  /// other limit switches once or twice, and a designed loop at rest never saturates.
  static constexpr double kChatterSeconds = 0.5;
  static constexpr std::int64_t kChatterMinSamples = 20;
  static constexpr double kChatterShare = 0.1;
  static constexpr std::int64_t kChatterMinSwitches = 6;
  /// ... or the output swung by more than the voltage limit (half its range: the limit is |u|
  /// where it last saturated) from one sample to the next on kSwingShare of the block's samples
  /// and kChatterMinSwitches times. A stale model (Ra x0.3 after identification, an adversarial
  /// session) left the output swinging +-10 V every sample at a period of about 3 samples,
  /// at a rail on only a third of them: too few switches between the rails, and the motor's
  /// jitter learnt as noise widened the band past the ringing.
  static constexpr double kSwingShare = 0.3;

  explicit ResponseMonitor(double period_s) : period_s_(period_s) {}

  /// Forget the step and the half-cycles: the adaptive controller is not running, or has just
  /// started. The noise estimate stays.
  void reset() {
    forget_response();
    block_samples_ = 0;
    rail_switches_ = 0;
    swings_ = 0;
    last_rail_ = 0;
  }

  /// Forget the step and the half-cycles, not the chatter check's block.
  void forget_response() {
    have_setpoint_ = false;
    step_size_ = 0.0;
    side_ = 0;
    half_cycles_ = 0;
    peak_ = 0.0;
    overshoot_samples_ = 0;
    rest_samples_ = 0;
  }

  /// Every sample: setpoint r, reading y (rad), the output u (V) and whether it `saturated`;
  /// `adaptive`: the adaptive controller runs this sample; `excited`: the PRBS is on (no step
  /// response to judge, but the controller's own output, `control` (u without the PRBS, within
  /// the limit; `control_saturated` when it reached it), is still checked for chatter: a
  /// design that chatters rail to rail under the PRBS went unnoticed until the PRBS stopped). The design's damping
  /// `zeta`, natural frequency `wn` (rad/s) and `band` (supervisor.oscillation_band, rad; 0
  /// turns the monitor off). Only an adaptive sample without the PRBS is judged; returns what it
  /// found at this sample, the caller acts on it.
  /// `designed_step`: the overshoot of the running design's own step response as a fraction of
  /// the step (designed_step_overshoot, the controller's zeros included), latched when a step
  /// starts; NaN for the continuous designed_overshoot(zeta).
  MonitorVerdict check(double r, double y, double u, bool saturated, bool adaptive, bool excited, double zeta,
                       double wn, double band, double control = 0.0, bool control_saturated = false,
                       double designed_step = std::numeric_limits<double>::quiet_NaN()) {
    // The noise is learnt from errors within the band, under any controller: a sensor's noise
    // can rise while the adaptive loop runs, and a fixed estimate then takes it for ringing. A
    // stale model's ringing at the Nyquist rate, which grows from below the band, is learnt
    // with it until the output saturates, and then is chatter.
    answered_step_ = false;
    const double effective_band = std::max(band, kNoiseBands * noise_std());
    const bool quiet = std::isfinite(r) && std::abs(r - y) <= effective_band;
    noise_.push(y, quiet, std::max(20.0, 2.0 / period_s_), std::max(5.0, 0.2 / period_s_));
    if (!adaptive) {
      reset();
      return MonitorVerdict::ok;
    }
    if (excited) {
      forget_response();
      if (band > 0.0 && check_chatter(control, control_saturated)) return MonitorVerdict::chatter;
      return MonitorVerdict::ok;
    }
    if (!(band > 0.0) || !std::isfinite(y) || !std::isfinite(r)) return MonitorVerdict::ok;
    const double e = r - y;
    const double settling_time = 4.0 / (std::max(zeta, 0.1) * wn);
    const auto rest_needed =
        std::max<std::int64_t>(3, std::llround(std::max(kRestSeconds, kRestSettlings * settling_time) / period_s_));
    rest_needed_ = rest_needed;
    if (!have_setpoint_ || r != setpoint_) {  // a new step: judged by its overshoot if from rest
      // The output's answer to a setpoint change (the paper form's kick on the error's jump
      // switches rail to rail for a few samples) is no chatter: a fresh block.
      block_samples_ = 0;
      rail_switches_ = 0;
      swings_ = 0;
      const bool from_rest = have_setpoint_ && rest_samples_ >= rest_needed;
      step_size_ = from_rest ? std::abs(e) : 0.0;
      step_overshoot_ = std::isfinite(designed_step) ? designed_step : designed_overshoot(zeta);
      step_sign_ = e > 0.0 ? 1 : -1;
      step_samples_ = 0;
      have_setpoint_ = true;
      setpoint_ = r;
      side_ = 0;
      half_cycles_ = 0;
      peak_ = 0.0;
      overshoot_samples_ = 0;
    }
    if (check_chatter(u, saturated)) return MonitorVerdict::chatter;
    rest_samples_ = std::abs(e) <= effective_band ? rest_samples_ + 1 : 0;
    // The overshoot: the error past the setpoint, against the step, until the response comes
    // to rest, within kOvershootSettlings designed settling times.
    const bool response_over = static_cast<double>(step_samples_++) * period_s_ > kOvershootSettlings * settling_time;
    answered_step_ = rest_samples_ >= rest_needed && step_size_ > 2.0 * effective_band;
    if (rest_samples_ >= rest_needed || response_over) step_size_ = 0.0;
    if (step_size_ > 2.0 * effective_band) {
      const double overshoot = -e * step_sign_;
      const double allowed = effective_band + (step_overshoot_ + kOvershootMargin) * step_size_;
      overshoot_samples_ = overshoot > allowed ? overshoot_samples_ + 1 : 0;
      const auto persist = std::max<std::int64_t>(2, std::llround(kPersistSeconds / period_s_));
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

  /// The last check() saw a judged step (from rest, larger than twice the band) come to rest
  /// within the band with no verdict on the way: the loop answered it as designed.
  [[nodiscard]] bool answered_step() const { return answered_step_; }

  /// A setpoint change now would be judged by its overshoot: the loop is adaptive and at rest.
  [[nodiscard]] bool judges_next_step() const { return have_setpoint_ && rest_samples_ >= rest_needed_; }

  /// The reading's noise, rad: from third differences (core/noise_estimate.hpp) over about
  /// 2 s of quiet samples, rising over 0.2 s.
  [[nodiscard]] double noise_std() const { return noise_.std_dev(); }

 private:
  bool check_chatter(double u, bool saturated) {
    if (saturated && u != 0.0) {
      const int rail = u > 0.0 ? 1 : -1;
      if (rail == -last_rail_) ++rail_switches_;
      last_rail_ = rail;
      limit_ = std::abs(u);
    }
    if (block_samples_ > 0 && limit_ > 0.0 && std::abs(u - last_u_) > limit_) ++swings_;
    last_u_ = u;
    const auto block = std::max<std::int64_t>(kChatterMinSamples, std::llround(kChatterSeconds / period_s_));
    if (++block_samples_ < block) return false;
    const auto needed = [block](double share) {
      return std::max<std::int64_t>(kChatterMinSwitches, std::llround(share * static_cast<double>(block)));
    };
    const bool chatters = rail_switches_ >= needed(kChatterShare) || swings_ >= needed(kSwingShare);
    block_samples_ = 0;
    rail_switches_ = 0;
    swings_ = 0;
    return chatters;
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
  std::int64_t rest_samples_ = 0;  ///< consecutive adaptive samples with |e| within the band
  std::int64_t block_samples_ = 0;  ///< samples in the chatter check's block so far
  std::int64_t rail_switches_ = 0;  ///< saturations at the other limit than the last, this block
  int last_rail_ = 0;               ///< the last saturation's sign, 0 for none
  std::int64_t swings_ = 0;         ///< steps of u larger than limit_, this block
  double last_u_ = 0.0;
  double limit_ = 0.0;              ///< |u| where it last saturated: the voltage limit, 0 before
  bool answered_step_ = false;
  std::int64_t rest_needed_ = 3;  ///< at the last check
  double step_overshoot_ = 0.0;   ///< the designed overshoot of the step being judged, a fraction
  NoiseEstimate noise_;
};

}  // namespace selftune
