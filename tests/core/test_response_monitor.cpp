// The performance monitor (core/response_monitor.hpp) and the noise estimate it shares with the
// safety monitor (core/noise_estimate.hpp), on synthetic signals with closed-form shapes.
#include <doctest/doctest.h>

#include <cmath>
#include <random>
#include <utility>

#include "core/noise_estimate.hpp"
#include "core/response_monitor.hpp"

using namespace selftune;

namespace {

constexpr double kZeta = 0.9, kWn = 4.0, kBand = 0.02, kLimit = 10.0;

/// The continuous second-order step response from 0 to 1 (a closed form).
double second_order_step(double t, double zeta, double wn) {
  if (t <= 0.0) return 0.0;
  const double wd = wn * std::sqrt(1.0 - zeta * zeta);
  return 1.0 - std::exp(-zeta * wn * t) * (std::cos(wd * t) + zeta / std::sqrt(1.0 - zeta * zeta) * std::sin(wd * t));
}

/// Feeds the monitor a signal sample by sample; returns the first verdict other than ok and when.
struct Found {
  MonitorVerdict verdict = MonitorVerdict::ok;
  double t = NAN;
};

class Bench {
 public:
  explicit Bench(double period, double noise = 0.0, unsigned seed = 1)
      : period_(period), monitor_(period), noise_(noise), random_(seed) {}

  /// Runs [t_, t_ + duration) with setpoint r(t), reading y(t) (noise added) and output u(t).
  template <class R, class Y, class U>
  Found run(double duration, bool adaptive, const R& r, const Y& y, const U& u, bool excited = false) {
    Found found;
    const auto samples = static_cast<long>(std::llround(duration / period_));
    for (long k = 0; k < samples; ++k, t_ += period_) {
      const double reading = y(t_) + (noise_ > 0.0 ? noise_ * gauss_(random_) : 0.0);
      const double output = u(t_);
      const MonitorVerdict v = monitor_.check(r(t_), reading, std::clamp(output, -kLimit, kLimit),
                                              std::abs(output) > kLimit, adaptive, excited, kZeta, kWn, kBand, 0.0,
                                              false, designed_step);
      if (v != MonitorVerdict::ok && found.verdict == MonitorVerdict::ok) found = {v, t_};
      answered_ += monitor_.answered_step();
    }
    return found;
  }
  [[nodiscard]] double t() const { return t_; }
  /// The design's own step overshoot given to the monitor (NaN: the continuous one of kZeta).
  double designed_step = NAN;
  /// Samples at which the monitor saw a judged step answered as designed, so far.
  [[nodiscard]] int answered() const { return answered_; }
  [[nodiscard]] const ResponseMonitor& monitor() const { return monitor_; }

 private:
  double period_;
  ResponseMonitor monitor_;
  double noise_;
  std::mt19937 random_;
  std::normal_distribution<double> gauss_{0.0, 1.0};
  double t_ = 0.0;
  int answered_ = 0;
};

const auto kQuiet = [](double) { return 0.0; };

}  // namespace

TEST_CASE("third differences: zero on a constant acceleration, 20 times the variance of white noise") {
  ThirdDifference d;
  for (int k = 0; k < 3; ++k) CHECK(std::isnan(d.push(0.5 * 3.0 * k * k + 2.0 * k + 1.0)));
  for (int k = 3; k < 50; ++k) CHECK(d.push(0.5 * 3.0 * k * k + 2.0 * k + 1.0) == doctest::Approx(0.0).epsilon(1e-12));

  // White noise of 3 mrad under a parabolic motion: the estimate within 5 % after 20,000 samples.
  std::mt19937 random(7);
  std::normal_distribution<double> gauss(0.0, 0.003);
  NoiseEstimate noise;
  for (int k = 0; k < 20000; ++k) noise.push(1e-4 * k * k + gauss(random), true, 20000.0);
  CHECK(noise.std_dev() == doctest::Approx(0.003).epsilon(0.05));
  CHECK(noise.learnt() == 20000 - 3);
  // Samples not learnt leave it as it was; a NaN is skipped without breaking the differences.
  const double before = noise.variance();
  for (int k = 0; k < 100; ++k) noise.push(std::sin(k), false, 20000.0);
  CHECK(noise.variance() == before);
  noise.push(NAN, true, 20000.0);
  CHECK(std::isfinite(noise.variance()));
}

TEST_CASE("the monitor passes the designed response: steps, noise, loads after the step, steps mid-response") {
  for (double period : {0.001, 0.01, 0.1}) {
    for (double noise : {0.0, 0.002}) {
      CAPTURE(period);
      CAPTURE(noise);
      Bench bench(period, noise);
      // At rest under the PD first (the noise is learnt there), then adaptive at rest.
      CHECK(bench.run(3.0, false, [](double) { return 1.0; }, [](double) { return 1.0; }, kQuiet).verdict ==
            MonitorVerdict::ok);
      CHECK(bench.run(2.0, true, [](double) { return 1.0; }, [](double) { return 1.0; }, kQuiet).verdict ==
            MonitorVerdict::ok);
      // A designed step of 1 rad (0.15 % overshoot), then, once at rest but within three
      // settling times, a load that pushes y 0.43 rad past the setpoint (a disturbance, not the
      // step's overshoot), recovering in 1 s.
      const double t0 = bench.t();
      auto y = [t0](double t) {
        const double s = t - t0 - 2.0;
        return 1.0 + second_order_step(t - t0, kZeta, kWn) + (s > 0.0 ? std::exp(-2.0 * s) * std::sin(3.0 * s) : 0.0);
      };
      CHECK(bench.run(6.0, true, [](double) { return 2.0; }, y, kQuiet).verdict == MonitorVerdict::ok);
      // A new setpoint while the motor still moves (0.3 s into a 2 -> 4 step, back to 3): the
      // motor's speed carries it 0.13 rad past 3 (the designed response to both, superposed)
      // with 0.29 rad left to go at the change; not judged as a step.
      const double t1 = bench.t();
      auto y2 = [t1](double t) {
        const double s = t - t1;
        return s < 0.3 ? 2.0 + 2.0 * second_order_step(s, kZeta, kWn)
                       : 2.0 + 2.0 * second_order_step(s, kZeta, kWn) - 1.0 * second_order_step(s - 0.3, kZeta, kWn);
      };
      CHECK(bench.run(5.0, true, [t1](double t) { return t - t1 < 0.3 ? 4.0 : 3.0; }, y2, kQuiet).verdict ==
            MonitorVerdict::ok);
      // Setpoint changes every 0.2 s, each answered by a few samples rail to rail (the paper
      // form's kick): no chatter, as no block passes without a change.
      const double t3 = bench.t();
      auto kicks = [t3, period](double t) {
        const long k = std::lround(std::fmod(t - t3, 0.2) / period);
        return k < 6 ? (k % 2 == 0 ? 12.0 : -12.0) : 0.0;
      };
      CHECK(bench.run(3.0, true, [t3](double t) { return 2.0 + std::floor((t - t3) / 0.2) * 0.01; },
                      [t3](double t) { return 2.0 + std::floor((t - t3) / 0.2) * 0.01; }, kicks)
                .verdict == MonitorVerdict::ok);
      // A big step braking at the other limit: one switch between the rails is no chatter.
      const double t2 = bench.t();
      auto u = [t2](double t) { return t - t2 < 0.5 ? 20.0 : (t - t2 < 0.9 ? -20.0 : 0.0); };
      auto y3 = [t2](double t) { return 3.0 - 10.0 * second_order_step(t - t2, kZeta, kWn); };
      CHECK(bench.run(5.0, true, [](double) { return -7.0; }, y3, u).verdict == MonitorVerdict::ok);
    }
  }
}

TEST_CASE("the monitor finds an overshoot beyond the design, a ringing that does not die out and a chattering output") {
  for (double period : {0.001, 0.01, 0.05}) {
    CAPTURE(period);
    // A step from rest overshooting by 60 % (zeta 0.16): found on its first overshoot.
    {
      Bench bench(period, 0.001);
      bench.run(3.0, false, [](double) { return 0.0; }, [](double) { return 0.0; }, kQuiet);
      bench.run(1.0, true, [](double) { return 0.0; }, [](double) { return 0.0; }, kQuiet);
      const double t0 = bench.t();
      const Found f = bench.run(5.0, true, [](double) { return 1.0; },
                                [t0](double t) { return second_order_step(t - t0, 0.16, kWn); }, kQuiet);
      CHECK(f.verdict == MonitorVerdict::overshoot);
      // the peak is at pi / wd = 0.8 s; the error passes the allowed 0.25 + band at about 0.55 s
      CHECK(f.t - t0 > 0.5);
      CHECK(f.t - t0 < 0.8);
    }
    // The same overshoot from a step made while the motor moved: the overshoot is not judged,
    // the ringing is (peaks of 0.42, 0.25, 0.15, 0.09 ...: each 0.6 of the one before).
    {
      Bench bench(period, 0.001);
      bench.run(3.0, false, [](double) { return 0.0; }, [](double) { return 0.0; }, kQuiet);
      bench.run(0.3, true, [](double) { return 0.5; }, [t = bench.t()](double now) { return now - t; }, kQuiet);
      const double t0 = bench.t();
      const Found f = bench.run(8.0, true, [](double) { return 1.0; },
                                [t0](double t) { return 0.3 + 0.7 * second_order_step(t - t0, 0.16, kWn); }, kQuiet);
      CHECK(f.verdict == MonitorVerdict::oscillation);
      CHECK(f.t - t0 < 4.0);
    }
    // The output switching between its limits every three samples, the motor stuck 1 rad from
    // the setpoint: found within two of the check's blocks. (A stale model's ringing at the
    // Nyquist rate grows from below the band and is learnt as noise until it saturates.)
    {
      Bench bench(period, 0.001);
      bench.run(3.0, false, [](double) { return 1.0; }, [](double) { return 1.0; }, kQuiet);
      bench.run(2.0, true, [](double) { return 1.0; }, [](double) { return 1.0; }, kQuiet);
      const double t0 = bench.t();
      const Found f = bench.run(5.0, true, [](double) { return 2.0; }, [](double) { return 1.0; },
                                [t0, period](double t) {
                                  const long k = std::lround((t - t0) / period);
                                  return k % 3 == 0 ? 12.0 : (k % 3 == 1 ? -12.0 : 0.0);
                                });
      CHECK(f.verdict == MonitorVerdict::chatter);
      CHECK(f.t - t0 <= 2.0 * std::max(0.5, 20 * period) + period);
    }
  }
}

TEST_CASE("a sensor's noise rising under the adaptive loop is learnt, not taken for ringing (adversarial session)") {
  // 2 mrad learnt under the PD, then 10 mrad at rest under the adaptive loop: with the estimate
  // kept fixed it fell back for "oscillation" on 20 of 20 seeds within 1-19 s.
  for (double period : {0.005, 0.01, 0.05}) {
    for (unsigned seed = 1; seed <= 10; ++seed) {
      CAPTURE(period);
      CAPTURE(seed);
      Bench bench(period, 0.002, seed);
      bench.run(5.0, false, [](double) { return 1.0; }, [](double) { return 1.0; }, kQuiet);
      std::mt19937 random(seed + 100);
      std::normal_distribution<double> noise(0.0, 0.008);  // 0.002 from the bench: 8.2 mrad in all
      CHECK(bench.run(60.0, true, [](double) { return 1.0; }, [&](double) { return 1.0 + noise(random); }, kQuiet)
                .verdict == MonitorVerdict::ok);
      CHECK(bench.monitor().noise_std() == doctest::Approx(0.0082).epsilon(0.15));
    }
  }
}

TEST_CASE("the monitor judges nothing while the PRBS runs, under the PD, or with the band at 0") {
  Bench bench(0.01, 0.001);
  bench.run(3.0, false, [](double) { return 0.0; }, [](double) { return 0.0; }, kQuiet);
  const auto chatter = [](double t) { return std::lround(t / 0.01) % 2 == 0 ? 12.0 : -12.0; };
  const auto ringing = [](double t) { return 0.5 * std::sin(M_PI * 2.0 * t); };
  CHECK(bench.run(5.0, false, [](double) { return 0.0; }, ringing, chatter).verdict == MonitorVerdict::ok);
  CHECK(bench.run(5.0, true, [](double) { return 0.0; }, ringing, chatter, true).verdict == MonitorVerdict::ok);
  ResponseMonitor off(0.01);
  for (int k = 0; k < 1000; ++k) {
    REQUIRE(off.check(0.0, ringing(k * 0.01), chatter(k * 0.01), true, true, false, kZeta, kWn, 0.0) ==
            MonitorVerdict::ok);
  }
}

TEST_CASE("a step from rest answered as designed is reported once, when it comes to rest; an overshoot never") {
  for (double period : {0.001, 0.01, 0.1}) {
    CAPTURE(period);
    Bench bench(period);
    const auto at = [](double value) { return [value](double) { return value; }; };
    bench.run(2.0, true, at(1.0), at(1.0), kQuiet);
    REQUIRE(bench.answered() == 0);
    // The designed response of 1 rad: at rest within the band after about its settling time.
    double t0 = bench.t();
    CHECK(bench.run(6.0, true, at(2.0), [t0](double t) { return 1.0 + second_order_step(t - t0, kZeta, kWn); }, kQuiet)
              .verdict == MonitorVerdict::ok);
    CHECK(bench.answered() == 1);
    // A step of twice the band is too small to be judged, and so to prove anything.
    CHECK(bench.run(3.0, true, at(2.03), at(2.03), kQuiet).verdict == MonitorVerdict::ok);
    CHECK(bench.answered() == 1);
    // A step overshooting 60 % (zeta 0.16): the overshoot, and no answer however it settles.
    t0 = bench.t();
    CHECK(bench.run(30.0, true, at(3.03), [t0](double t) { return 2.03 + second_order_step(t - t0, 0.16, kWn); }, kQuiet)
              .verdict == MonitorVerdict::overshoot);
    CHECK(bench.answered() == 1);
  }
}

TEST_CASE("a step is judged against the design's own overshoot when the caller knows it (the paper form's zeros)") {
  // A step overshooting 60 % (zeta 0.16): an overshoot against zeta 0.9's 0.15 %, none against
  // a design whose own step overshoots 50 % (0.6 < 0.5 + 0.25), and one against 30 %.
  for (const auto& [designed, verdict] :
       {std::pair{NAN, MonitorVerdict::overshoot}, {0.5, MonitorVerdict::ok}, {0.3, MonitorVerdict::overshoot}}) {
    CAPTURE(designed);
    Bench bench(0.01);
    bench.designed_step = designed;
    const auto at = [](double value) { return [value](double) { return value; }; };
    bench.run(2.0, true, at(1.0), at(1.0), kQuiet);
    const double t0 = bench.t();
    const Found found =
        bench.run(2.0, true, at(2.0), [t0](double t) { return 1.0 + second_order_step(t - t0, 0.16, kWn); }, kQuiet);
    CHECK(found.verdict == verdict);
  }
}
