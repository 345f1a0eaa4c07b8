#include <doctest/doctest.h>

#include <cmath>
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
  const bool stuck = monitor.check_output(s, 1, config);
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

TEST_CASE("runaway: the error grows for runaway_after with the output saturated the corrective way") {
  SafetyConfig config = checks_off();
  config.runaway_after = 1.0;  // 4 samples at 0.25 s
  // A reversed plant: r = 0, the settings push +10 V against a negative error, y climbs.
  SafetyMonitor monitor(kTs);
  int faulted_at = -1;
  for (int n = 0; n < 10 && faulted_at < 0; ++n) {
    monitor.check_reading(0.1 * n, config);
    if (monitor.check_output(output(0.0, 10.0, true), -1, config)) faulted_at = n;
  }
  // At n = 0 the error is 0 (no direction): samples 1..5 span 1 s, the error grew 0.1 to 0.5 rad.
  CHECK(faulted_at == 5);
  CHECK(monitor.reason() == FaultReason::runaway);

  // The same readings with the settings' sign positive: +10 V on a negative error is not
  // corrective, so nothing is judged.
  SafetyMonitor positive(kTs);
  for (int n = 0; n < 10; ++n) {
    positive.check_reading(0.1 * n, config);
    CHECK_FALSE(positive.check_output(output(0.0, 10.0, true), 1, config));
  }
  // Saturated the corrective way while the error shrinks (a large step being taken): fine.
  SafetyMonitor step(kTs);
  for (int n = 0; n < 10; ++n) {
    step.check_reading(0.1 * n, config);
    CHECK_FALSE(step.check_output(output(2.0, 10.0, true), 1, config));
  }
  // Growth within kRunawayGrowth (a motor stalled against a load): not a runaway.
  SafetyMonitor stalled(kTs);
  for (int n = 0; n < 10; ++n) {
    stalled.check_reading(-0.004 * n, config);
    CHECK_FALSE(stalled.check_output(output(0.0, 10.0, true), 1, config));
  }
  // One unsaturated sample starts the count again; 0 turns the check off.
  SafetyMonitor interrupted(kTs);
  for (int n = 0; n < 12; ++n) {
    interrupted.check_reading(-0.1 * n, config);
    CHECK_FALSE(interrupted.check_output(output(0.0, 10.0, n % 4 != 3), 1, config));
  }
  // An error that changes sign, growing (a loop oscillating between the rails): not a runaway.
  SafetyMonitor oscillating(kTs);
  for (int n = 1; n < 12; ++n) {
    const double y = (n % 2 ? 1.0 : -1.0) * 0.1 * n;
    oscillating.check_reading(y, config);
    CHECK_FALSE(oscillating.check_output(output(0.0, y > 0 ? -10.0 : 10.0, true), 1, config));
  }
  config.runaway_after = 0.0;
  SafetyMonitor off(kTs);
  for (int n = 0; n < 12; ++n) {
    off.check_reading(-0.1 * n, config);
    CHECK_FALSE(off.check_output(output(0.0, 10.0, true), 1, config));
  }
}
