#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <string>

#include "drivers/comedi/comedi_driver.hpp"
#include "tests/drivers/hardware_checks.hpp"

using namespace selftune;

namespace doctest {
template <>
struct StringMaker<IoStatus> {
  static String convert(IoStatus s) {
    switch (s) {
      case IoStatus::ok: return "ok";
      case IoStatus::io_error: return "io_error";
      case IoStatus::out_of_range: return "out_of_range";
      case IoStatus::not_finite: return "not_finite";
    }
    return "?";
  }
};
}  // namespace doctest

namespace {

constexpr lsampl_t kMax16 = 65535;
comedi_range bipolar10{-10.0, 10.0, UNIT_volt};

/// comedi_to_phys returns NaN at the ends of the scale by default; the comparisons want the
/// number, so switch the library's global behaviour for the scope of a test.
struct OorAsNumber {
  comedi_oor_behavior old = comedi_set_global_oor_behavior(COMEDI_OOR_NUMBER);
  ~OorAsNumber() { comedi_set_global_oor_behavior(old); }
};

/// The linear polynomials comedi_get_hardcal_converter builds from a range (lib/calib.c).
comedi_polynomial_t hardcal_to_physical(const comedi_range& r, lsampl_t maxdata) {
  comedi_polynomial_t p{};
  p.order = 1;
  p.expansion_origin = 0.0;
  p.coefficients[0] = r.min;
  p.coefficients[1] = (r.max - r.min) / maxdata;
  return p;
}

comedi_polynomial_t hardcal_from_physical(const comedi_range& r, lsampl_t maxdata) {
  comedi_polynomial_t p{};
  p.order = 1;
  p.expansion_origin = r.min;
  p.coefficients[0] = 0.0;
  p.coefficients[1] = maxdata / (r.max - r.min);
  return p;
}

/// Shaped like an NI M-series soft calibration: cubic about midscale for the ADC, a slightly
/// off-nominal gain and offset for the DAC.
comedi_polynomial_t softcal_ai() {
  comedi_polynomial_t p{};
  p.order = 3;
  p.expansion_origin = 32767.5;
  p.coefficients[0] = 0.0012;          // V of offset at midscale
  p.coefficients[1] = 20.0 / 65535 * 1.0021;  // V per code, 0.21 % gain error
  p.coefficients[2] = 2.0e-12;
  p.coefficients[3] = -3.0e-16;
  return p;
}

comedi_polynomial_t softcal_ao() {
  comedi_polynomial_t p{};
  p.order = 2;
  p.expansion_origin = 0.0;
  p.coefficients[0] = 32767.5 - 7.25;  // codes at 0 V
  p.coefficients[1] = 65535 / 20.0 * 0.9987;
  p.coefficients[2] = 0.75;
  return p;
}

double closed_form(const comedi_polynomial_t& p, double x) {
  double sum = 0.0;
  for (unsigned i = 0; i <= p.order; ++i) sum += p.coefficients[i] * std::pow(x - p.expansion_origin, i);
  return sum;
}

ComediConfig rig_config() {
  ComediConfig c;
  c.sensor_gain = -0.5;
  c.sensor_offset = 0.25;
  c.actuator_gain = 2.5;
  c.output_limit = 4.0;
  return c;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Conversions against comedilib's own functions and closed forms.

TEST_CASE("linear input: 16-bit +-10 V equals comedi_to_phys for every code, and the closed form") {
  OorAsNumber oor;
  const auto in = ComediInputConverter::linear(bipolar10, kMax16);
  CHECK(in.to_volts(0) == -10.0);
  CHECK(in.to_volts(kMax16) == 10.0);
  CHECK(in.to_volts(32767) == doctest::Approx(-10.0 / 65535).epsilon(1e-12));
  CHECK(in.to_volts(32768) == doctest::Approx(10.0 / 65535).epsilon(1e-12));
  int mismatches = 0;
  for (lsampl_t code = 0; code <= kMax16; ++code) {
    if (in.to_volts(code) != comedi_to_phys(code, &bipolar10, kMax16)) ++mismatches;
    REQUIRE(in.to_volts(code) == doctest::Approx(-10.0 + 20.0 * code / 65535.0).epsilon(1e-13).scale(10.0));
  }
  CHECK(mismatches == 0);
}

TEST_CASE("linear input: 12-bit unipolar 0..5 V equals comedi_to_phys") {
  OorAsNumber oor;
  comedi_range uni5{0.0, 5.0, UNIT_volt};
  const auto in = ComediInputConverter::linear(uni5, 4095);
  CHECK(in.to_volts(0) == 0.0);
  CHECK(in.to_volts(4095) == 5.0);
  CHECK(in.to_volts(819) == doctest::Approx(1.0).epsilon(1e-12));
  for (lsampl_t code = 0; code <= 4095; ++code) REQUIRE(in.to_volts(code) == comedi_to_phys(code, &uni5, 4095));
}

TEST_CASE("linear output: equals comedi_from_phys across the range, midscale at 0 V") {
  const auto out = ComediOutputConverter::linear(bipolar10, kMax16);
  CHECK(out.to_code(-10.0) == 0);
  CHECK(out.to_code(10.0) == kMax16);
  CHECK(out.to_code(0.0) == 32768);  // s = 32767.5, rounded half up as comedi_from_phys does
  CHECK(out.to_code(5.0) == 49151);  // 15 / 20 * 65535 = 49151.25
  for (int k = -200000; k <= 200000; k += 7) {
    const double v = k * 5e-5;
    REQUIRE(out.to_code(v) == comedi_from_phys(v, &bipolar10, kMax16));
  }
  // Beyond the range both clamp.
  CHECK(out.to_code(-12.0) == 0);
  CHECK(comedi_from_phys(-12.0, &bipolar10, kMax16) == 0);
  CHECK(out.to_code(12.0) == kMax16);
  CHECK(comedi_from_phys(12.0, &bipolar10, kMax16) == kMax16);
  CHECK(out.to_code(std::numeric_limits<double>::infinity()) == kMax16);
  CHECK(out.to_code(-std::numeric_limits<double>::infinity()) == 0);
  CHECK(out.to_code(std::nan("")) == 32768);  // NaN is sent as 0 V, never as code 0 (-10 V)
}

TEST_CASE("linear output: round trip through the input conversion stays within half a code") {
  const auto in = ComediInputConverter::linear(bipolar10, kMax16);
  const auto out = ComediOutputConverter::linear(bipolar10, kMax16);
  for (lsampl_t code = 0; code <= kMax16; code += 13) REQUIRE(out.to_code(in.to_volts(code)) == code);
  const double lsb = 20.0 / 65535;
  for (int k = -1000; k <= 1000; ++k) {
    const double v = k * 0.00987;
    REQUIRE(std::abs(in.to_volts(out.to_code(v)) - v) <= 0.5 * lsb + 1e-12);
  }
}

TEST_CASE("soft-calibrated input: equals comedi_to_physical and the polynomial's closed form") {
  const comedi_polynomial_t p = softcal_ai();
  const auto in = ComediInputConverter::polynomial(p, bipolar10, kMax16);
  CHECK(in.calibrated());
  // At the expansion origin only the constant term is left.
  CHECK(in.to_volts(32767) == doctest::Approx(p.coefficients[0] - 0.5 * p.coefficients[1] +
                                              0.25 * p.coefficients[2] - 0.125 * p.coefficients[3])
                                  .epsilon(1e-12));
  int mismatches = 0;
  for (lsampl_t code = 0; code <= kMax16; ++code) {
    if (in.to_volts(code) != comedi_to_physical(code, &p)) ++mismatches;
    REQUIRE(in.to_volts(code) == doctest::Approx(closed_form(p, code)).epsilon(1e-12).scale(10.0));
  }
  CHECK(mismatches == 0);
  // Not the nominal conversion: the offset and the gain error show.
  const auto nominal = ComediInputConverter::linear(bipolar10, kMax16);
  CHECK(std::abs(in.to_volts(60000) - nominal.to_volts(60000)) > 0.01);
}

TEST_CASE("soft-calibrated output: equals comedi_from_physical inside the scale, clamps outside") {
  const comedi_polynomial_t p = softcal_ao();
  const auto out = ComediOutputConverter::polynomial(p, bipolar10, kMax16);
  CHECK(out.to_code(0.0) == 32760);  // nearbyint(32760.25)
  for (int k = -99000; k <= 99000; k += 11) {
    const double v = k * 1e-4;
    REQUIRE(closed_form(p, v) >= 0.0);
    REQUIRE(closed_form(p, v) <= kMax16);
    REQUIRE(out.to_code(v) == comedi_from_physical(v, &p));
    REQUIRE(std::abs(static_cast<double>(out.to_code(v)) - closed_form(p, v)) <= 0.5);
  }
  // comedi_from_physical does not clamp (a negative value would wrap); the converter does.
  REQUIRE(closed_form(p, -10.05) < 0.0);
  CHECK(out.to_code(-10.05) == 0);
  REQUIRE(closed_form(p, 10.05) > kMax16);
  CHECK(out.to_code(10.05) == kMax16);
}

TEST_CASE("the hardware-calibration polynomials give the same conversion as the range") {
  const auto linear_in = ComediInputConverter::linear(bipolar10, kMax16);
  const auto poly_in = ComediInputConverter::polynomial(hardcal_to_physical(bipolar10, kMax16), bipolar10, kMax16);
  for (lsampl_t code = 0; code <= kMax16; ++code) {
    REQUIRE(poly_in.to_volts(code) == doctest::Approx(linear_in.to_volts(code)).epsilon(1e-14).scale(10.0));
  }
  const auto linear_out = ComediOutputConverter::linear(bipolar10, kMax16);
  const auto poly_out =
      ComediOutputConverter::polynomial(hardcal_from_physical(bipolar10, kMax16), bipolar10, kMax16);
  for (int k = -1000; k <= 1000; ++k) {
    const double v = k * 0.01;
    // Only exact half-code ties may round differently (floor(s + 0.5) against nearbyint).
    const long d = static_cast<long>(poly_out.to_code(v)) - static_cast<long>(linear_out.to_code(v));
    REQUIRE(std::abs(d) <= 1);
  }
}

TEST_CASE("converters reject what they cannot convert") {
  comedi_range empty{1.0, 1.0, UNIT_volt};
  CHECK_THROWS_AS((void)ComediInputConverter::linear(empty, kMax16), DriverError);
  CHECK_THROWS_AS((void)ComediOutputConverter::linear(bipolar10, 0), DriverError);
  comedi_polynomial_t p = softcal_ai();
  p.order = COMEDI_MAX_NUM_POLYNOMIAL_COEFFICIENTS;  // one past the coefficients
  CHECK_THROWS_AS((void)ComediInputConverter::polynomial(p, bipolar10, kMax16), DriverError);
  p = softcal_ao();
  p.coefficients[1] = std::nan("");
  CHECK_THROWS_AS((void)ComediOutputConverter::polynomial(p, bipolar10, kMax16), DriverError);
}

// ---------------------------------------------------------------------------------------------
// Out-of-range reporting and unit scaling.

TEST_CASE("out of range: codes 0 and maxdata are reported, not turned into numbers") {
  const ComediConfig config = rig_config();
  for (bool calibrated : {false, true}) {
    CAPTURE(calibrated);
    const auto in = calibrated ? ComediInputConverter::polynomial(softcal_ai(), bipolar10, kMax16)
                               : ComediInputConverter::linear(bipolar10, kMax16);
    const ComediSignalPath path(config, in, ComediOutputConverter::linear(bipolar10, kMax16));
    CHECK(in.out_of_range(0));
    CHECK(in.out_of_range(kMax16));
    CHECK_FALSE(in.out_of_range(1));
    CHECK_FALSE(in.out_of_range(kMax16 - 1));
    CHECK(path.reading(0).status == IoStatus::out_of_range);
    CHECK(path.reading(kMax16).status == IoStatus::out_of_range);
    CHECK(path.reading(1).status == IoStatus::ok);
    CHECK(path.reading(kMax16 - 1).status == IoStatus::ok);
    CHECK(path.reading(1).value == doctest::Approx(-0.5 * in.to_volts(1) + 0.25));
  }
}

TEST_CASE("sensor scaling: angle = sensor_gain * volts + sensor_offset") {
  const ComediConfig config = rig_config();  // -0.5 rad/V, +0.25 rad
  const auto in = ComediInputConverter::linear(bipolar10, kMax16);
  const ComediSignalPath path(config, in, ComediOutputConverter::linear(bipolar10, kMax16));
  for (lsampl_t code = 1; code < kMax16; code += 97) {
    const Reading r = path.reading(code);
    REQUIRE(r.status == IoStatus::ok);
    REQUIRE(r.value == doctest::Approx(-0.5 * (-10.0 + 20.0 * code / 65535.0) + 0.25).epsilon(1e-12));
  }
  // 49151.25 codes is +5 V: -2.5 + 0.25 rad.
  CHECK(path.reading(49151).value == doctest::Approx(-0.5 * (-10.0 + 20.0 * 49151 / 65535.0) + 0.25));
  CHECK(path.reading(49151).value == doctest::Approx(-2.25).epsilon(1e-4));
}

TEST_CASE("a reading that is not finite is reported as such") {
  comedi_polynomial_t p{};
  p.order = 1;
  p.coefficients[0] = 0.0;
  p.coefficients[1] = 1e308;  // finite, but 40000 codes of it is not
  ComediConfig config = rig_config();
  config.sensor_gain = 1.0;
  const ComediSignalPath path(config, ComediInputConverter::polynomial(p, bipolar10, kMax16),
                              ComediOutputConverter::linear(bipolar10, kMax16));
  CHECK(path.reading(40000).status == IoStatus::not_finite);
  CHECK(path.reading(40000).value == 0.0);
}

TEST_CASE("actuator scaling: dac = motor / actuator_gain, clamped to output_limit and the AO range") {
  ComediConfig config = rig_config();  // 2.5 motor V per DAC V, +-4 V at the DAC
  const auto out = ComediOutputConverter::linear(bipolar10, kMax16);
  const ComediSignalPath path(config, ComediInputConverter::linear(bipolar10, kMax16), out);
  CHECK(path.dac_min() == -4.0);
  CHECK(path.dac_max() == 4.0);

  ComediCommand c = path.command(5.0);
  CHECK(c.status == IoStatus::ok);
  CHECK(c.dac_volts == doctest::Approx(2.0));
  CHECK(c.code == comedi_from_phys(2.0, &bipolar10, kMax16));
  CHECK(c.code == 39321);  // 12 / 20 * 65535 = 39321

  c = path.command(-7.5);
  CHECK(c.dac_volts == doctest::Approx(-3.0));
  CHECK(c.code == comedi_from_phys(-3.0, &bipolar10, kMax16));

  c = path.command(20.0);  // 8 V at the DAC, over the limit
  CHECK(c.status == IoStatus::ok);
  CHECK(c.dac_volts == 4.0);
  CHECK(c.code == comedi_from_phys(4.0, &bipolar10, kMax16));
  c = path.command(-1e9);
  CHECK(c.dac_volts == -4.0);
  CHECK(c.code == comedi_from_phys(-4.0, &bipolar10, kMax16));

  c = path.command(0.0);
  CHECK(c.dac_volts == 0.0);
  CHECK(c.code == 32768);

  // The narrower of output_limit and the AO range wins.
  comedi_range bipolar5{-5.0, 5.0, UNIT_volt};
  config.output_limit = 10.0;
  const ComediSignalPath narrow(config, ComediInputConverter::linear(bipolar10, kMax16),
                                ComediOutputConverter::linear(bipolar5, kMax16));
  CHECK(narrow.dac_min() == -5.0);
  CHECK(narrow.dac_max() == 5.0);
  CHECK(narrow.command(100.0).code == kMax16);
  CHECK(narrow.command(100.0).dac_volts == 5.0);

  // A negative gain inverts the command.
  config.actuator_gain = -2.0;
  const ComediSignalPath inverted(config, ComediInputConverter::linear(bipolar10, kMax16), out);
  CHECK(inverted.command(3.0).dac_volts == doctest::Approx(-1.5));
  CHECK(inverted.command(3.0).code == comedi_from_phys(-1.5, &bipolar10, kMax16));
}

TEST_CASE("a command that is not finite sends 0 V and says so") {
  const ComediSignalPath path(rig_config(), ComediInputConverter::linear(bipolar10, kMax16),
                              ComediOutputConverter::polynomial(softcal_ao(), bipolar10, kMax16));
  for (double bad : {std::nan(""), std::numeric_limits<double>::infinity(),
                     -std::numeric_limits<double>::infinity()}) {
    const ComediCommand c = path.command(bad);
    CHECK(c.status == IoStatus::not_finite);
    CHECK(c.dac_volts == 0.0);
    const comedi_polynomial_t p = softcal_ao();
    CHECK(c.code == comedi_from_physical(0.0, &p));
    CHECK(c.code == 32760);
  }
}

TEST_CASE("an output limit that excludes the whole AO range is refused") {
  ComediConfig config = rig_config();
  config.output_limit = 1.0;
  comedi_range high{2.0, 5.0, UNIT_volt};
  CHECK_THROWS_WITH_AS(ComediSignalPath(config, ComediInputConverter::linear(bipolar10, kMax16),
                                        ComediOutputConverter::linear(high, kMax16)),
                       "comedi.output_limit 1 V leaves nothing of the AO range [2, 5] V", DriverError);
}

// ---------------------------------------------------------------------------------------------
// Configuration.

TEST_CASE("names of the analog references and calibration modes round-trip") {
  for (ComediAref a : {ComediAref::ground, ComediAref::common, ComediAref::diff, ComediAref::other}) {
    CHECK(comedi_aref_from_string(to_string(a)) == a);
  }
  CHECK(std::string(to_string(ComediAref::diff)) == "diff");
  CHECK_FALSE(comedi_aref_from_string("differential").has_value());
  CHECK(comedi_calibration_from_string("auto") == ComediCalibration::automatic);
  CHECK(comedi_calibration_from_string("soft") == ComediCalibration::soft);
  CHECK(comedi_calibration_from_string("none") == ComediCalibration::none);
  CHECK_FALSE(comedi_calibration_from_string("hard").has_value());
}

TEST_CASE("the default config is valid") {
  const ComediConfig c;
  CHECK_FALSE(c.validate().has_value());
  CHECK(c.device == "/dev/comedi0");
  CHECK(c.ai.subdevice == -1);
  CHECK(c.ao.subdevice == -1);
  CHECK(c.calibration == ComediCalibration::automatic);
}

TEST_CASE("validation names every offending field") {
  struct Case {
    const char* field;
    void (*apply)(ComediConfig&);
    const char* message;
  };
  const double nan = std::nan("");
  static double bad_value;  // captureless lambdas below read it
  const Case cases[] = {
      {"comedi.device", [](ComediConfig& c) { c.device.clear(); }, "comedi.device must not be empty"},
      {"comedi.ai.subdevice", [](ComediConfig& c) { c.ai.subdevice = -2; },
       "comedi.ai.subdevice -2 must be in [-1, 255]"},
      {"comedi.ai.subdevice", [](ComediConfig& c) { c.ai.subdevice = 256; },
       "comedi.ai.subdevice 256 must be in [-1, 255]"},
      {"comedi.ai.channel", [](ComediConfig& c) { c.ai.channel = -1; }, "comedi.ai.channel -1 must be in [0, 65535]"},
      {"comedi.ai.range", [](ComediConfig& c) { c.ai.range = -1; }, "comedi.ai.range -1 must be in [0, 255]"},
      {"comedi.ai.aref", [](ComediConfig& c) { c.ai.aref = static_cast<ComediAref>(9); },
       "comedi.ai.aref must be ground, common or diff"},
      {"comedi.ai.aref", [](ComediConfig& c) { c.ai.aref = ComediAref::other; },
       "comedi.ai.aref other is refused: on NI boards it selects the internal calibration source, not the input "
       "pin (use ground, common or diff)"},
      {"comedi.ao.subdevice", [](ComediConfig& c) { c.ao.subdevice = -5; },
       "comedi.ao.subdevice -5 must be in [-1, 255]"},
      {"comedi.ao.channel", [](ComediConfig& c) { c.ao.channel = 70000; },
       "comedi.ao.channel 70000 must be in [0, 65535]"},
      {"comedi.ao.range", [](ComediConfig& c) { c.ao.range = 300; }, "comedi.ao.range 300 must be in [0, 255]"},
      {"comedi.ao.aref", [](ComediConfig& c) { c.ao.aref = static_cast<ComediAref>(-1); },
       "comedi.ao.aref must be ground, common or diff"},
      {"comedi.ao.aref", [](ComediConfig& c) { c.ao.aref = ComediAref::other; },
       "comedi.ao.aref other is refused: on NI boards it selects the internal calibration source, not the input "
       "pin (use ground, common or diff)"},
      {"comedi.sensor_gain", [](ComediConfig& c) { c.sensor_gain = 0.0; },
       "comedi.sensor_gain 0 must be finite, nonzero and within +-1e6"},
      {"comedi.sensor_gain", [](ComediConfig& c) { c.sensor_gain = bad_value; }, nullptr},
      {"comedi.sensor_gain", [](ComediConfig& c) { c.sensor_gain = -2e6; },
       "comedi.sensor_gain -2e+06 must be finite, nonzero and within +-1e6"},
      {"comedi.sensor_offset", [](ComediConfig& c) { c.sensor_offset = 2e4; },
       "comedi.sensor_offset 20000 must be in [-10000, 10000]"},
      {"comedi.sensor_offset", [](ComediConfig& c) { c.sensor_offset = bad_value; }, nullptr},
      {"comedi.actuator_gain", [](ComediConfig& c) { c.actuator_gain = 0.0; },
       "comedi.actuator_gain 0 must be finite, nonzero and within +-1e6"},
      {"comedi.actuator_gain", [](ComediConfig& c) { c.actuator_gain = bad_value; }, nullptr},
      {"comedi.output_limit", [](ComediConfig& c) { c.output_limit = 0.0; },
       "comedi.output_limit 0 must be in (0, 1000]"},
      {"comedi.output_limit", [](ComediConfig& c) { c.output_limit = -1.0; },
       "comedi.output_limit -1 must be in (0, 1000]"},
      {"comedi.output_limit", [](ComediConfig& c) { c.output_limit = bad_value; }, nullptr},
      {"comedi.calibration", [](ComediConfig& c) { c.calibration = static_cast<ComediCalibration>(7); },
       "comedi.calibration must be auto, soft or none"},
      {"comedi.calibration_file",
       [](ComediConfig& c) {
         c.calibration = ComediCalibration::none;
         c.calibration_file = "/tmp/cal";
       },
       "comedi.calibration_file is set but comedi.calibration is none"},
  };
  for (double value : {nan, std::numeric_limits<double>::infinity()}) {
    bad_value = value;
    for (const Case& k : cases) {
      const std::string field = k.field;
      CAPTURE(field);
      ComediConfig c;
      k.apply(c);
      const auto e = c.validate();
      REQUIRE(e.has_value());
      CHECK(e->field == k.field);
      if (k.message != nullptr) CHECK(e->message == k.message);
      CHECK(e->message.rfind(k.field, 0) == 0);
    }
  }
}

TEST_CASE("validation accepts the edges and negative gains, and takes a prefix") {
  ComediConfig c;
  c.ai.subdevice = 0;
  c.ao.subdevice = 255;
  c.ai.channel = 65535;
  c.ao.range = 255;
  c.sensor_gain = -1e6;
  c.actuator_gain = -0.01;
  c.sensor_offset = -1e4;
  c.output_limit = 1e3;
  c.calibration = ComediCalibration::soft;
  c.calibration_file = "/var/lib/comedi/calibrations/ni_pcimio_pci-6251_comedi0";
  CHECK_FALSE(c.validate().has_value());
  c.sensor_gain = 0.0;
  const auto e = c.validate("rig.");
  REQUIRE(e.has_value());
  CHECK(e->field == "rig.sensor_gain");
}

// ---------------------------------------------------------------------------------------------
// The driver without a board.

TEST_CASE("configure() on a missing device throws one clear line") {
  ComediConfig config;
  config.device = "/dev/comedi-nonexistent";
  ComediDriver driver(config);
  CHECK(driver.name() == "comedi");
  CHECK(driver.description() == "comedi /dev/comedi-nonexistent (not configured)");
  try {
    driver.configure();
    FAIL("configure() did not throw");
  } catch (const DriverError& e) {
    const std::string what = e.what();
    CHECK(what.rfind("cannot open /dev/comedi-nonexistent: ", 0) == 0);
    CHECK(what == "cannot open /dev/comedi-nonexistent: No such file or directory");
    CHECK(what.find('\n') == std::string::npos);
  }
  // Still unconfigured and safe to use.
  CHECK(driver.read().status == IoStatus::io_error);
  CHECK(driver.write(1.0) == IoStatus::io_error);
  CHECK_FALSE(driver.signal_path().has_value());
  CHECK_NOTHROW(driver.deactivate());
  CHECK_NOTHROW(driver.deactivate());
}

TEST_CASE("configure() on a file that is not a Comedi device says so") {
  ComediConfig config;
  config.device = "/dev/null";
  ComediDriver driver(config);
  try {
    driver.configure();
    FAIL("configure() did not throw");
  } catch (const DriverError& e) {
    const std::string what = e.what();
    CHECK(what.rfind("cannot open /dev/null: ", 0) == 0);
    CHECK(what.find("not a Comedi device") != std::string::npos);
  }
}

TEST_CASE("configure() validates the config before touching the device") {
  ComediConfig config;
  config.device = "/dev/comedi-nonexistent";
  config.ai.channel = -3;
  ComediDriver driver(config);
  CHECK_THROWS_WITH_AS(driver.configure(), "comedi.ai.channel -3 must be in [0, 65535]", DriverError);
}

TEST_CASE("activate() before configure() throws, and the other lifecycle calls are safe on an unopened driver") {
  ComediDriver driver(ComediConfig{});
  CHECK_THROWS_AS(driver.activate(), DriverError);
  CHECK(driver.read().status == IoStatus::io_error);
  CHECK(driver.write(0.0) == IoStatus::io_error);
  driver.deactivate();
  driver.deactivate();
}

// ---------------------------------------------------------------------------------------------
// On a real board, only when asked: SELFTUNE_COMEDI_DEVICE=/dev/comedi0 (optionally
// SELFTUNE_COMEDI_AI_CHANNEL and SELFTUNE_COMEDI_AI_AREF). The first case writes 0 V only; the
// loopback case, only with SELFTUNE_COMEDI_LOOPBACK=<AI channel wired to AO 0>, writes up to
// +-4.5 V: disconnect the amplifier first. test_comedi_fake runs both on the fake board.

TEST_CASE("hardware: configure, activate, read, write 0 V, deactivate") {
  const char* device = std::getenv("SELFTUNE_COMEDI_DEVICE");
  if (device == nullptr || *device == '\0') {
    MESSAGE("skipped: set SELFTUNE_COMEDI_DEVICE (for example /dev/comedi0) to run the hardware test");
    return;
  }
  ComediConfig config;
  config.device = device;
  hardware_checks::apply_environment(config);
  hardware_checks::read_at_rest(config);
}

TEST_CASE("hardware loopback: AO 0 to an AI channel, amplifier disconnected, verifies the calibration") {
  const char* device = std::getenv("SELFTUNE_COMEDI_DEVICE");
  const char* channel = std::getenv("SELFTUNE_COMEDI_LOOPBACK");
  if (device == nullptr || *device == '\0' || channel == nullptr || *channel == '\0') {
    MESSAGE("skipped: set SELFTUNE_COMEDI_DEVICE and SELFTUNE_COMEDI_LOOPBACK (the AI channel wired to AO 0, "
            "amplifier disconnected) to run the loopback check");
    return;
  }
  ComediConfig config;
  config.device = device;
  hardware_checks::apply_environment(config);
  config.ai.channel = std::atoi(channel);
  hardware_checks::loopback(config);
}
