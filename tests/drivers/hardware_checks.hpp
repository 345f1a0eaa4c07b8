#pragma once
// The checks docs/comedi.md runs on a real board, shared by test_comedi (a board named by
// SELFTUNE_COMEDI_DEVICE) and test_comedi_fake (the fake PCI-6251), so that the procedure itself
// runs in CI. Both leave the output at 0 V.

#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <string>

#include "drivers/comedi/comedi_driver.hpp"

namespace hardware_checks {

/// SELFTUNE_COMEDI_AI_CHANNEL and SELFTUNE_COMEDI_AI_AREF, if set, applied to `config`.
inline void apply_environment(selftune::ComediConfig& config) {
  if (const char* channel = std::getenv("SELFTUNE_COMEDI_AI_CHANNEL")) config.ai.channel = std::atoi(channel);
  if (const char* aref = std::getenv("SELFTUNE_COMEDI_AI_AREF")) {
    const auto parsed = selftune::comedi_aref_from_string(aref);
    REQUIRE_MESSAGE(parsed.has_value(), "SELFTUNE_COMEDI_AI_AREF must be ground, common or diff");
    config.ai.aref = *parsed;
  }
}

/// 100 samples of the input through the driver, calibration included; writes 0 V only. With
/// the default scaling (1 rad/V, 0 rad) the figures it prints are volts, which is how
/// docs/comedi.md measures the sensor gain.
inline void read_at_rest(const selftune::ComediConfig& config) {
  using namespace selftune;
  ComediDriver driver(config);
  REQUIRE_NOTHROW(driver.configure());
  MESSAGE(driver.description());
  CHECK(driver.description().find(config.device) != std::string::npos);
  REQUIRE(driver.signal_path().has_value());
  const comedi_range& r = driver.signal_path()->input().range();
  // A calibration polynomial may reach a little beyond the nominal range.
  const double bound = std::abs(config.sensor_gain) * std::max(std::abs(r.min), std::abs(r.max)) * 1.1 +
                       std::abs(config.sensor_offset);

  REQUIRE_NOTHROW(driver.activate());
  constexpr int kSamples = 100;
  int ok = 0;
  int out_of_range = 0;
  double sum = 0.0;
  double lo = std::numeric_limits<double>::infinity();
  double hi = -std::numeric_limits<double>::infinity();
  for (int n = 0; n < kSamples; ++n) {
    const Reading reading = driver.read();
    CAPTURE(n);
    CHECK((reading.status == IoStatus::ok || reading.status == IoStatus::out_of_range));
    if (reading.status == IoStatus::out_of_range) ++out_of_range;
    if (reading.status == IoStatus::ok) {
      ++ok;
      CHECK(std::isfinite(reading.value));
      CHECK(std::abs(reading.value) <= bound);
      sum += reading.value;
      lo = std::min(lo, reading.value);
      hi = std::max(hi, reading.value);
    }
  }
  if (ok > 0) {
    MESSAGE("input: mean " << sum / ok << ", min " << lo << ", max " << hi << " (" << ok << " of " << kSamples
                           << " in range, " << out_of_range << " out of range)");
  } else {
    MESSAGE("input: all " << kSamples << " readings out of range");
  }
  CHECK(driver.write(0.0) == IoStatus::ok);
  driver.deactivate();
  driver.deactivate();
  CHECK(driver.write(0.0) == IoStatus::io_error);  // inactive: the output stays at 0 V
  CHECK(driver.read().status != IoStatus::io_error);
}

/// The loopback check, with the amplifier disconnected: a staircase up to +-4.5 V on the AO
/// channel of `config`, read back on its AI channel (wired to that AO), both through the
/// driver's conversions. Soft-calibrated, each step must agree within 10 mV (the 6251's
/// specified absolute accuracy of AI and AO together is a few mV); uncalibrated, within
/// 0.2 V, which only proves the wiring. Ends at 0 V.
inline void loopback(selftune::ComediConfig config) {
  using namespace selftune;
  config.sensor_gain = 1.0;  // readings and commands in volts
  config.sensor_offset = 0.0;
  config.actuator_gain = 1.0;
  config.output_limit = 5.0;
  ComediDriver driver(config);
  REQUIRE_NOTHROW(driver.configure());
  MESSAGE(driver.description());
  const bool calibrated = driver.signal_path()->input().calibrated() && driver.signal_path()->output().calibrated();
  const double tolerance = calibrated ? 0.010 : 0.2;
  REQUIRE_NOTHROW(driver.activate());
  double worst = 0.0;
  for (double volts : {0.0, 1.0, -1.0, 2.5, -2.5, 4.5, -4.5, 0.0}) {
    CAPTURE(volts);
    REQUIRE(driver.write(volts) == IoStatus::ok);
    (void)driver.read();  // lets the DAC and the input settle
    constexpr int kSamples = 20;
    double sum = 0.0;
    for (int n = 0; n < kSamples; ++n) {
      const Reading r = driver.read();
      REQUIRE(r.status == IoStatus::ok);
      sum += r.value;
    }
    const double error = sum / kSamples - volts;
    MESSAGE("loopback: wrote " << volts << " V, read " << sum / kSamples << " V, error " << error * 1e3 << " mV");
    CHECK(std::abs(error) <= tolerance);
    worst = std::max(worst, std::abs(error));
  }
  MESSAGE("loopback: worst error " << worst * 1e3 << " mV (" << std::string(calibrated ? "soft-calibrated" : "uncalibrated")
                                   << ", at most " << tolerance * 1e3 << " mV)");
  CHECK(driver.write(0.0) == IoStatus::ok);
  driver.deactivate();
}

}  // namespace hardware_checks
