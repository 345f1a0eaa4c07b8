#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <random>
#include <string>
#include <vector>

#include "core/safety_monitor.hpp"

using namespace selftune;

namespace {

// Ts = 0.25 s and max_rate = 4 rad/s: a jump allowance of exactly 1 rad per period.
constexpr double kTs = 0.25;

SafetyConfig checks_off() { return SafetyConfig{-1e4, 1e4, 0.0, 0.0, 0.0}; }

/// One sample as the loops run it; returns the fault entered before or after the step.
FaultReason sample(SafetyMonitor& monitor, double y, const SafetyConfig& config, bool saturated = false) {
  const FaultReason before = monitor.check_reading(y, config);
  Sample s;
  s.saturated = saturated;
  const bool stuck = monitor.check_output(s, config);
  return stuck ? FaultReason::sensor_stuck : before;
}

/// The sample index at which `readings` first faults, -1 if never.
int first_fault(SafetyMonitor& monitor, const std::vector<double>& readings, const SafetyConfig& config,
                bool saturated = false) {
  for (std::size_t n = 0; n < readings.size(); ++n) {
    if (sample(monitor, readings[n], config, saturated) != FaultReason::none) return static_cast<int>(n);
  }
  return -1;
}

}  // namespace

TEST_CASE("soft limits: the first reading outside faults, on that sample, and the fault latches") {
  SafetyConfig config = checks_off();
  config.position_min = -1.0;
  config.position_max = 2.0;
  SafetyMonitor monitor(kTs);
  CHECK(first_fault(monitor, {0.0, 1.0, 2.0, -1.0, 2.5, 1.0}, config) == 4);  // the limits themselves are inside
  CHECK(monitor.faulted());
  CHECK(monitor.reason() == FaultReason::soft_limit);
  // Back inside: still in fault, and no new fault is reported.
  CHECK(monitor.check_reading(1.0, config) == FaultReason::none);
  CHECK(monitor.faulted());
  CHECK(monitor.check_reading(-3.0, config) == FaultReason::none);
  CHECK(monitor.reason() == FaultReason::soft_limit);
  // Below the lower limit, too.
  SafetyMonitor below(kTs);
  CHECK(first_fault(below, {0.0, -0.5, -1.0000001}, config) == 2);
}

TEST_CASE("jump check: a step larger than max_rate Ts faults; missed periods widen the allowance") {
  SafetyConfig config = checks_off();
  config.max_rate = 4.0;  // 1 rad per period
  SafetyMonitor monitor(kTs);
  CHECK(first_fault(monitor, {0.0, 1.0, 0.0, 1.0, 2.5}, config) == 4);  // 1 rad is allowed, 1.5 is not
  CHECK(monitor.reason() == FaultReason::sensor_jump);

  SafetyMonitor late(kTs);
  CHECK(sample(late, 0.0, config) == FaultReason::none);
  late.add_missed_periods(2);  // three periods pass before the next reading: 3 rad allowed
  CHECK(sample(late, 3.0, config) == FaultReason::none);
  CHECK(sample(late, 4.0, config) == FaultReason::none);   // back to 1 rad per period
  CHECK(sample(late, 5.01, config) == FaultReason::sensor_jump);

  // The first reading has nothing to jump from.
  SafetyMonitor first(kTs);
  CHECK(sample(first, 1000.0, config) == FaultReason::none);
}

TEST_CASE("a failed read (NaN) is a sensor_read fault whatever the checks, and is no reading to jump from") {
  SafetyMonitor monitor(kTs);
  CHECK(sample(monitor, 0.5, checks_off()) == FaultReason::none);
  CHECK(sample(monitor, NAN, checks_off()) == FaultReason::sensor_read);
  CHECK(monitor.reason() == FaultReason::sensor_read);
  CHECK(monitor.last_y() == 0.5);  // the last good reading stays
  SafetyMonitor infinite(kTs);
  CHECK(infinite.check_reading(INFINITY, checks_off()) == FaultReason::sensor_read);
}

TEST_CASE("stuck check: an unchanged reading with the output saturated for stuck_after s, only while saturated") {
  SafetyConfig config = checks_off();
  config.stuck_after = 1.0;  // 4 periods
  SafetyMonitor monitor(kTs);
  // Sample 0 has no previous reading; samples 1..4 repeat it: the fault is at sample 4.
  CHECK(first_fault(monitor, std::vector<double>(10, 0.3), config, true) == 4);
  CHECK(monitor.reason() == FaultReason::sensor_stuck);

  // Not saturated: an unchanging reading is a loop at rest.
  SafetyMonitor resting(kTs);
  CHECK(first_fault(resting, std::vector<double>(50, 0.3), config, false) == -1);

  // A sample without saturation, or one that moves, starts the count again.
  SafetyMonitor interrupted(kTs);
  for (int n = 0; n < 4; ++n) CHECK(sample(interrupted, 0.3, config, true) == FaultReason::none);
  CHECK(sample(interrupted, 0.3, config, false) == FaultReason::none);
  for (int n = 0; n < 3; ++n) CHECK(sample(interrupted, 0.3, config, true) == FaultReason::none);
  CHECK(sample(interrupted, 0.3001, config, true) == FaultReason::none);
  for (int n = 0; n < 3; ++n) CHECK(sample(interrupted, 0.3001, config, true) == FaultReason::none);
  CHECK(sample(interrupted, 0.3001, config, true) == FaultReason::sensor_stuck);
}

TEST_CASE("the first reason is kept: a later check or trip() changes nothing until clear()") {
  SafetyConfig config{-1.0, 1.0, 4.0, 0.0};
  SafetyMonitor monitor(kTs);
  CHECK(sample(monitor, 0.0, config) == FaultReason::none);
  // Outside the limits and a jump at once: the soft limit is checked first.
  CHECK(sample(monitor, 5.0, config) == FaultReason::soft_limit);
  CHECK(sample(monitor, -5.0, config) == FaultReason::none);
  CHECK_FALSE(monitor.trip(FaultReason::overrun));
  CHECK(sample(monitor, NAN, config) == FaultReason::none);
  CHECK(monitor.reason() == FaultReason::soft_limit);

  // A fault the caller found is latched the same way.
  SafetyMonitor tripped(kTs);
  CHECK(tripped.trip(FaultReason::actuator_write));
  CHECK(sample(tripped, 5.0, config) == FaultReason::none);
  CHECK(tripped.reason() == FaultReason::actuator_write);
}

TEST_CASE("clear() returns to running and forgets the last reading: a jump across the fault is no new fault") {
  SafetyConfig config{-10.0, 10.0, 4.0, 0.0};
  SafetyMonitor monitor(kTs);
  CHECK(sample(monitor, 0.0, config) == FaultReason::none);
  CHECK(sample(monitor, 2.0, config) == FaultReason::sensor_jump);
  CHECK(sample(monitor, 8.0, config) == FaultReason::none);  // held at 0 V; the readings go on
  monitor.clear();
  CHECK_FALSE(monitor.faulted());
  CHECK(monitor.reason() == FaultReason::none);
  CHECK(std::isnan(monitor.last_y()));
  CHECK(sample(monitor, 0.0, config) == FaultReason::none);  // 8 rad from the last reading
  CHECK(sample(monitor, 1.0, config) == FaultReason::none);
  CHECK(sample(monitor, 2.5, config) == FaultReason::sensor_jump);  // checked again from there

  // A cause that persists faults again at the next sample.
  monitor.clear();
  config.position_max = 1.0;
  CHECK(sample(monitor, 3.0, config) == FaultReason::soft_limit);

  // The stuck count starts again after a clear; held samples do not count.
  SafetyConfig stuck = checks_off();
  stuck.stuck_after = 1.0;
  SafetyMonitor held(kTs);
  CHECK(held.trip(FaultReason::overrun));
  for (int n = 0; n < 10; ++n) CHECK(sample(held, 0.3, stuck, true) == FaultReason::none);
  held.clear();
  CHECK(first_fault(held, std::vector<double>(10, 0.3), stuck, true) == 4);
}

TEST_CASE("every check off at 0 and the default limits: wild readings and a stuck output never fault") {
  SafetyMonitor monitor(kTs);
  const SafetyConfig defaults;
  CHECK(defaults.max_rate == 0.0);
  CHECK(defaults.stuck_after == 0.0);
  for (int n = 0; n < 100; ++n) {
    const double y = (n % 2 == 0 ? 1.0 : -1.0) * 9999.0 * (n < 50 ? 1.0 : 0.0);
    CHECK(sample(monitor, y, defaults, true) == FaultReason::none);
  }
  CHECK_FALSE(monitor.faulted());
  CHECK(sample(monitor, 10000.5, defaults) == FaultReason::soft_limit);
}

TEST_CASE("fault reasons have the names the server reports") {
  CHECK(std::string(to_string(FaultReason::none)) == "none");
  CHECK(std::string(to_string(FaultReason::soft_limit)) == "soft_limit");
  CHECK(std::string(to_string(FaultReason::sensor_jump)) == "sensor_jump");
  CHECK(std::string(to_string(FaultReason::sensor_stuck)) == "sensor_stuck");
  CHECK(std::string(to_string(FaultReason::sensor_read)) == "sensor_read");
  CHECK(std::string(to_string(FaultReason::actuator_write)) == "actuator_write");
  CHECK(std::string(to_string(FaultReason::overrun)) == "overrun");
}

namespace {

/// A sample the loop computed: setpoint r, output u, saturated or not.
Sample output(double r, double u, bool saturated) {
  Sample s;
  s.r = r;
  s.u = u;
  s.saturated = saturated;
  return s;
}

}  // namespace

TEST_CASE("runaway: the motor accelerates away for runaway_after under a saturated output") {
  SafetyConfig config = checks_off();
  config.runaway_after = 0.3;  // three segments of 10 samples at 10 ms
  constexpr double kFast = 0.01;
  // Runs y(n) with the output saturated at u(n) (r = r(n)); the sample that faulted, -1 if none.
  const auto run = [&](SafetyMonitor& monitor, int samples, const auto& y, const auto& u, const auto& r,
                       const auto& saturated) {
    // A second of regulation at y(0) first: the check trusts no noise estimate of fewer than
    // 50 readings.
    for (int n = 0; n < 100; ++n) {
      monitor.check_reading(y(0), config);
      monitor.check_output(output(r(0), 0.0, false), config);
    }
    for (int n = 0; n < samples; ++n) {
      monitor.check_reading(y(n), config);
      if (monitor.check_output(output(r(n), u(n), saturated(n)), config)) return n;
    }
    return -1;
  };
  const auto always = [](int) { return true; };
  const auto at_zero = [](int) { return 0.0; };
  const auto plus_10 = [](int) { return 10.0; };

  // Accelerating from rest, y = -t^2, with +10 V: the error is 0 at n = 0 (no direction), so
  // the run starts at n = 1 and has lasted runaway_after (30 samples) at n = 31. The parabola
  // through |r - y| = (0.01 n)^2 is exact there: c2 = 0.09 rad per window squared, no noise,
  // 0.09 rad of growth. It faults on sample 31.
  const auto accelerating = [&](int n) { return -std::pow(n * kFast, 2); };
  SafetyMonitor reversed(kFast);
  CHECK(run(reversed, 100, accelerating, plus_10, at_zero, always) == 31);
  CHECK(reversed.reason() == FaultReason::runaway);
  // The output's sign does not matter: a controller pushing away (wrong sign) runs away too.
  SafetyMonitor pushing_away(kFast);
  CHECK(run(pushing_away, 100, accelerating, [](int) { return -10.0; }, at_zero, always) == 31);
  // Towards a top speed from below, as any motor does that a load or a reversal drives away.
  SafetyMonitor overpowered(kFast);
  const auto towards_top_speed = [&](int n) { return -2.0 * (n * kFast - 0.1 * (1.0 - std::exp(-n * kFast / 0.1))); };
  CHECK(run(overpowered, 100, towards_top_speed, plus_10, at_zero, always) == 31);

  // Braking from 2 rad/s at 4 rad/s^2 (an overshoot the saturated output stops in 0.5 s,
  // 0.5 rad out) never faults, also with 10 mrad of sensor noise, on every one of 200 seeds
  // (the run is judged on every sample from 0.3 s on: 5 standard errors, not 3).
  const auto braking = [&](int n) {
    const double t = std::min(n * kFast, 0.5);
    return 2.0 * t - 2.0 * t * t;
  };
  SafetyMonitor clean(kFast);
  CHECK(run(clean, 100, braking, [](int) { return -10.0; }, at_zero, always) == -1);
  int noisy_faults = 0;
  for (unsigned seed = 1; seed <= 200; ++seed) {
    std::mt19937 generator(seed);
    std::normal_distribution<double> noise(0.0, 0.01);
    std::vector<double> noisy(100);
    for (int n = 0; n < 100; ++n) noisy[static_cast<std::size_t>(n)] = braking(n) + noise(generator);
    SafetyMonitor monitor(kFast);
    if (run(monitor, 100, [&](int n) { return noisy[static_cast<std::size_t>(n)]; }, [](int) { return -10.0; },
            at_zero, always) >= 0) {
      ++noisy_faults;
    }
  }
  CHECK(noisy_faults == 0);
  // The same braking mirrored into an acceleration (time reversed) faults: the test is speed.
  SafetyMonitor speeding_up(kFast);
  CHECK(run(speeding_up, 100, [&](int n) { return braking(50 - std::min(n, 50)) - 0.5; },
            [](int) { return -10.0; }, at_zero, always) >= 0);

  // Slow plants under noise (found by an adversarial session): at Ts = 0.1 s and 20 mrad, a
  // motor braking gently for 20 s never faults on any of 200 seeds, and one accelerating away
  // as gently (0.02 rad/s^2) faults on every seed, later than a fast one but within 20 s.
  SafetyConfig slow_config = config;
  slow_config.runaway_after = 0.25;
  int braking_faults = 0, accelerating_caught = 0;
  for (unsigned seed = 1; seed <= 200; ++seed) {
    std::mt19937 generator(seed);
    std::normal_distribution<double> noise(0.0, 0.02);
    SafetyMonitor braking_slowly(0.1), speeding_slowly(0.1);
    bool braked = false, caught = false;
    for (int n = 0; n < 60; ++n) {  // regulation at rest first, as in run()
      braking_slowly.check_reading(noise(generator), slow_config);
      braking_slowly.check_output(output(0.0, 0.0, false), slow_config);
      speeding_slowly.check_reading(-0.1 + noise(generator), slow_config);
      speeding_slowly.check_output(output(0.0, 0.0, false), slow_config);
    }
    for (int n = 0; n < 200; ++n) {
      const double t = 0.1 * n;
      const double away = 0.5 * t - 0.0125 * t * t;  // 0.5 rad/s, stopping at 20 s
      braking_slowly.check_reading(-away + noise(generator), slow_config);
      braked = braked || braking_slowly.check_output(output(0.0, 10.0, true), slow_config);
      speeding_slowly.check_reading(-(0.1 + 0.01 * t * t) + noise(generator), slow_config);
      caught = caught || speeding_slowly.check_output(output(0.0, 10.0, true), slow_config);
    }
    braking_faults += braked;
    accelerating_caught += caught;
  }
  CHECK(braking_faults == 0);
  CHECK(accelerating_caught == 200);

  // Creeping at 0.01 rad/s (a stall against a load): growth 0.003 rad over the window, not one.
  SafetyMonitor creeping(kFast);
  CHECK(run(creeping, 200, [&](int n) { return -0.01 * n * kFast; }, plus_10, at_zero, always) == -1);
  // Sensor noise dips the output off the limit every few samples (adversarial session: under
  // 10 mrad a load beyond the motor's torque never faulted, its longest saturated run 17
  // samples): the run goes on while the output is at one limit on 60 % of its samples.
  SafetyMonitor interrupted(kFast);
  CHECK(run(interrupted, 200, accelerating, plus_10, at_zero, [](int n) { return n % 25 != 24; }) >= 0);
  SafetyMonitor dipping(kFast);
  CHECK(run(dipping, 200, accelerating, plus_10, at_zero, [](int n) { return n % 4 != 3; }) >= 0);
  // At the limit on half the samples only, it starts again: the controller is not held at full output.
  SafetyMonitor half_saturated(kFast);
  CHECK(run(half_saturated, 200, accelerating, plus_10, at_zero, [](int n) { return n % 2 == 0; }) == -1);
  // A setpoint that moves (a trajectory) does not start it again: the motor's own motion away
  // from the setpoint's side is fitted (adversarial session: a reversed loop following a
  // setpoint changed every 0.05-1 s, even by 10 mrad, reached -1754 rad with no fault).
  SafetyMonitor new_setpoints(kFast);
  CHECK(run(new_setpoints, 200, accelerating, plus_10, [](int n) { return 1e-9 * (n / 25); }, always) == 31);
  SafetyMonitor ramp(kFast);
  CHECK(run(ramp, 200, accelerating, plus_10, [](int n) { return 0.02 * n; }, always) == 31);
  // A motor accelerating after a setpoint that ramps away faster than it can follow (output at
  // the limit toward it, the error growing): it moves toward the setpoint, not a runaway.
  SafetyMonitor chasing(kFast);
  CHECK(run(chasing, 200, [&](int n) { return std::pow(n * kFast, 2); }, plus_10, [](int n) { return 1.0 + 0.05 * n; },
            always) == -1);
  // An output at either limit in turn starts it again.
  SafetyMonitor reversing_output(kFast);
  CHECK(run(reversing_output, 200, accelerating, [](int n) { return n % 25 < 12 ? 10.0 : -10.0; }, at_zero,
            always) == -1);
  // An error that changes sign, growing (a loop oscillating between the rails): not a runaway.
  SafetyMonitor oscillating(kFast);
  CHECK(run(oscillating, 200, [&](int n) { return (n % 20 < 10 ? 1.0 : -1.0) * 0.01 * n; },
            [](int n) { return n % 20 < 10 ? -10.0 : 10.0; }, at_zero, always) == -1);
  config.runaway_after = 0.0;
  SafetyMonitor off(kFast);
  CHECK(run(off, 200, accelerating, plus_10, at_zero, always) == -1);
}
