// The Comedi driver against the fake PCI-6251 (fake_comedi.hpp): every configure path and
// refusal, the 0 V code at every exit, errno in the fault report, calibrated against nominal
// conversion, and a closed loop through the emulated motor. The calibration file is parsed
// by the real comedilib.
#include <doctest/doctest.h>

#include <stdlib.h>

#include <array>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <optional>
#include <string>
#include <vector>

#include "drivers/comedi/comedi_driver.hpp"
#include "tests/drivers/fake_comedi.hpp"
#include "tests/drivers/hardware_checks.hpp"

using namespace selftune;
namespace fake = fake_comedi;

namespace {

constexpr lsampl_t kNominalZero = 32768;  // 0 V on +-10 V and +-5 V, 16 bit: floor(32767.5 + 0.5)

/// A fresh fake board and a scratch folder with a matching calibration file.
struct Rig {
  std::filesystem::path dir;
  std::string calibration;

  Rig() {
    fake::reset();
    char pattern[] = "/tmp/selftune-fake-comedi-XXXXXX";
    REQUIRE(mkdtemp(pattern) != nullptr);
    dir = pattern;
    calibration = (dir / "ni_pcimio_pci-6251_comedi0").string();
    fake::write_calibration_file(calibration);
    fake::board().calibration_path = calibration;
  }
  ~Rig() {
    std::error_code ec;
    std::filesystem::remove_all(dir, ec);
  }
  Rig(const Rig&) = delete;
  Rig& operator=(const Rig&) = delete;

  [[nodiscard]] std::string file(const std::string& name, const std::string& text) const {
    const std::string path = (dir / name).string();
    std::ofstream(path) << text;
    return path;
  }
};

/// The position sensor on AI 0 and the amplifier on AO 0, scaled as the fake rig is wired.
ComediConfig rig_config() {
  ComediConfig c;
  c.sensor_gain = 1.0 / 3.0;  // rad/V: the fake's 3 V/rad
  c.actuator_gain = 2.5;      // motor V per DAC V
  c.output_limit = 4.0;
  return c;
}

/// The loopback: AI 1 reads AO 0 (sensor and actuator gains 1, so read() gives volts).
ComediConfig loopback_config() {
  ComediConfig c;
  c.ai.channel = 1;
  return c;
}

/// The AO writes of the last session (from the last open to the close after it).
struct Session {
  std::vector<fake::Event> ao_writes;
  bool opened = false;
  bool closed = false;
};

Session last_session() {
  Session s;
  const std::vector<fake::Event> all = fake::events();
  std::size_t start = all.size();
  for (std::size_t i = all.size(); i-- > 0;) {
    if (all[i].kind == fake::EventKind::open) {
      start = i;
      break;
    }
  }
  if (start == all.size()) return s;
  s.opened = true;
  for (std::size_t i = start + 1; i < all.size(); ++i) {
    if (all[i].kind == fake::EventKind::close) {
      s.closed = true;
      break;
    }
    if (all[i].kind == fake::EventKind::write && all[i].subdevice == fake::kAoSubdevice) s.ao_writes.push_back(all[i]);
  }
  return s;
}

/// configure() must throw a DriverError; returns its message.
std::string refusal(ComediDriver& driver) {
  try {
    driver.configure();
  } catch (const DriverError& e) {
    return e.what();
  }
  FAIL("configure() did not throw");
  return "";
}

bool contains(const std::string& text, const std::string& part) { return text.find(part) != std::string::npos; }

/// After a refused configure(): closed, and if the AO was reached, the first AO write was the
/// nominal 0 V code and the last one (before the close) `zero`.
void check_ends_at_zero(const ComediDriver& driver, const std::string& message, std::optional<lsampl_t> zero) {
  CAPTURE(message);
  CHECK(fake::open_handles() == 0);
  CHECK(driver.description() == "comedi " + driver.config().device + " (not configured: " + message + ")");
  CHECK_FALSE(driver.signal_path().has_value());
  const Session s = last_session();
  if (!s.opened) return;  // refused before comedi_open
  CHECK(s.closed);
  if (!zero) {
    CHECK(s.ao_writes.empty());
    return;
  }
  REQUIRE_FALSE(s.ao_writes.empty());
  CHECK(s.ao_writes.front().code == kNominalZero);
  CHECK(s.ao_writes.back().code == *zero);
  CHECK(s.ao_writes.back().channel == static_cast<unsigned>(driver.config().ao.channel));
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// The fake itself, and the real calibration parser on its file.

TEST_CASE("fake board: the subdevice table, ranges and flags of a PCI-6251") {
  Rig rig;
  comedi_t* dev = comedi_open("/dev/comedi0");
  REQUIRE(dev != nullptr);
  CHECK(std::string(comedi_get_driver_name(dev)) == "ni_pcimio");
  CHECK(std::string(comedi_get_board_name(dev)) == "pci-6251");
  CHECK(comedi_get_n_subdevices(dev) == 14);
  CHECK(comedi_find_subdevice_by_type(dev, COMEDI_SUBD_AI, 0) == 0);
  CHECK(comedi_find_subdevice_by_type(dev, COMEDI_SUBD_AO, 0) == 1);
  CHECK(comedi_find_subdevice_by_type(dev, COMEDI_SUBD_DIO, 0) == 2);
  CHECK(comedi_find_subdevice_by_type(dev, COMEDI_SUBD_COUNTER, 0) == 11);
  CHECK(comedi_get_subdevice_type(dev, 3) == COMEDI_SUBD_UNUSED);

  CHECK(comedi_get_n_channels(dev, 0) == 16);
  CHECK(comedi_get_maxdata(dev, 0, 0) == 65535);
  const int ai_flags = comedi_get_subdevice_flags(dev, 0);
  for (int flag : {SDF_READABLE, SDF_SOFT_CALIBRATED, SDF_GROUND, SDF_COMMON, SDF_DIFF, SDF_OTHER}) {
    CHECK((ai_flags & flag) == flag);
  }
  const double ai_max[] = {10, 5, 2, 1, 0.5, 0.2, 0.1};
  REQUIRE(comedi_get_n_ranges(dev, 0, 0) == 7);
  for (unsigned r = 0; r < 7; ++r) {
    const comedi_range* range = comedi_get_range(dev, 0, 0, r);
    REQUIRE(range != nullptr);
    CHECK(range->min == -ai_max[r]);
    CHECK(range->max == ai_max[r]);
    CHECK(range->unit == UNIT_volt);
  }

  CHECK(comedi_get_n_channels(dev, 1) == 2);
  CHECK(comedi_get_maxdata(dev, 1, 0) == 65535);
  const int ao_flags = comedi_get_subdevice_flags(dev, 1);
  const int ao_expected = SDF_WRITABLE | SDF_GROUND | SDF_SOFT_CALIBRATED;
  CHECK((ao_flags & ao_expected) == ao_expected);
  CHECK((ao_flags & (SDF_DIFF | SDF_COMMON | SDF_OTHER)) == 0);
  REQUIRE(comedi_get_n_ranges(dev, 1, 0) == 3);
  CHECK(comedi_get_range(dev, 1, 0, 0)->max == 10.0);
  CHECK(comedi_get_range(dev, 1, 0, 1)->max == 5.0);
  CHECK((comedi_get_range(dev, 1, 0, 2)->unit & RF_EXTERNAL) != 0);
  CHECK(comedi_get_n_channels(dev, 2) == 8);

  // Out-of-range indices fail as comedilib does: -1 / NULL / 0 and an errno.
  CHECK(comedi_get_n_channels(dev, 14) == -1);
  CHECK(comedi_errno() == EINVAL);
  CHECK(comedi_get_range(dev, 0, 16, 0) == nullptr);
  CHECK(comedi_get_maxdata(dev, 1, 2) == 0);

  char* path = comedi_get_default_calibration_path(dev);
  REQUIRE(path != nullptr);
  CHECK(std::string(path) == rig.calibration);
  free(path);
  CHECK(comedi_close(dev) == 0);
  CHECK(fake::open_handles() == 0);
  CHECK(comedi_close(dev) == -1);  // closed: the handle is no longer valid
  CHECK(comedi_errno() == EBADF);

  fake::board().calibration_path.clear();
  CHECK(fake::default_calibration_path() == "/var/lib/comedi/calibrations/ni_pcimio_pci-6251_comedi0");
  fake::board().device = "/dev/comedi3";
  CHECK(fake::default_calibration_path() == "/var/lib/comedi/calibrations/ni_pcimio_pci-6251_comedi3");
}

TEST_CASE("fake board: the real comedilib parses its calibration file, which undoes the raw errors") {
  Rig rig;
  comedi_calibration_t* cal = comedi_parse_calibration_file(rig.calibration.c_str());
  REQUIRE(cal != nullptr);
  CHECK(std::string(cal->driver_name) == "ni_pcimio");
  CHECK(std::string(cal->board_name) == "pci-6251");
  for (unsigned range = 0; range < 7; ++range) {
    CAPTURE(range);
    comedi_polynomial_t p{};
    REQUIRE(comedi_get_softcal_converter(0, 5, range, COMEDI_TO_PHYSICAL, cal, &p) == 0);
    // A code from the fake ADC, through the file's polynomial, gives the input volts back.
    const double full = std::array<double, 7>{10, 5, 2, 1, 0.5, 0.2, 0.1}[range];
    for (double fraction : {-0.9, -0.3, 0.0, 0.4, 0.95}) {
      const double volts = fraction * full;
      const double back = comedi_to_physical(fake::ai_code(volts, range), &p);
      CHECK(std::abs(back - volts) <= 0.6 * 2.0 * full / 65535 * 1.006);
    }
  }
  for (unsigned channel = 0; channel < 2; ++channel) {
    for (unsigned range = 0; range < 2; ++range) {
      comedi_polynomial_t p{};
      REQUIRE(comedi_get_softcal_converter(1, channel, range, COMEDI_FROM_PHYSICAL, cal, &p) == 0);
      for (double volts : {-4.0, -0.5, 0.0, 1.25, 4.5}) {
        CHECK(comedi_from_physical(volts, &p) == fake::ao_calibrated_code(volts, range));
      }
    }
    comedi_polynomial_t p{};
    CHECK(comedi_get_softcal_converter(1, channel, 2, COMEDI_FROM_PHYSICAL, cal, &p) == -1);  // external range
  }
  // The raw errors are not small enough to hide: the calibrated 0 V code is not the nominal one.
  CHECK(fake::ao_calibrated_code(0.0, 0) != kNominalZero);
  CHECK(std::abs(static_cast<long>(fake::ao_calibrated_code(0.0, 0)) - static_cast<long>(kNominalZero)) > 50);
  comedi_cleanup_calibration(cal);
}

TEST_CASE("fake board: SELFTUNE_FAKE_COMEDI's keys, and its errors") {
  Rig rig;
  CHECK(fake::apply("reversed_sensor=1,amplifier_gain=2.5,read_error_after=100,calibration_file=/x/cal") == "");
  const fake::Board& b = fake::board();
  CHECK(b.reversed_sensor);
  CHECK(b.amplifier_gain == 2.5);
  CHECK(b.read_error_after == 100);
  CHECK(b.read_error == EIO);  // the count alone means EIO
  CHECK(b.calibration_path == "/x/cal");
  CHECK(fake::apply("read_error=ETIME,write_error=EACCES,write_error_after=3,lock_busy=1,open_error=ENOTTY") == "");
  CHECK(b.read_error == ETIME);
  CHECK(b.write_error == EACCES);
  CHECK(b.write_error_after == 3);
  CHECK(b.lock_busy == 1);
  CHECK(b.open_error == ENOTTY);
  CHECK(fake::apply("dead_sensor=true,dead_sensor_volts=-2.5,amplifier_disconnected=1,period=0.01") == "");
  CHECK(b.dead_sensor);
  CHECK(b.dead_sensor_volts == -2.5);
  CHECK(b.amplifier_disconnected);
  CHECK(b.period_s == 0.01);
  CHECK(fake::apply("sensor_gian=1") == "unknown key sensor_gian");
  CHECK(fake::apply("read_error=EWHAT") == "bad value \"EWHAT\" for read_error");
  CHECK(fake::apply("lock_busy=14") == "bad value \"14\" for lock_busy");
  CHECK(fake::apply("period") == "\"period\" is not key=value");
  CHECK(fake::apply("noise_std=-1") == "bad value \"-1\" for noise_std");
}

TEST_CASE("fake board: rig faults for the commissioning check move the reading as wired") {
  struct Case {
    const char* name;
    void (*fault)(fake::Board&);
    int direction;  // sign of the reading's change for a positive pulse: +1, -1, 0
    bool plant_moves;
  };
  const Case cases[] = {
      {"healthy", [](fake::Board&) {}, +1, true},
      {"reversed sensor", [](fake::Board& b) { b.reversed_sensor = true; }, -1, true},
      {"dead sensor", [](fake::Board& b) { b.dead_sensor = true; }, 0, true},
      {"disconnected amplifier", [](fake::Board& b) { b.amplifier_disconnected = true; }, 0, false},
  };
  for (const Case& k : cases) {
    const std::string name = k.name;
    CAPTURE(name);
    Rig rig;
    k.fault(fake::board());
    ComediDriver driver(rig_config());
    REQUIRE_NOTHROW(driver.configure());
    driver.activate();
    const Reading before = driver.read();
    REQUIRE(before.status == IoStatus::ok);
    // A small short pulse: 1 V at the motor for 0.2 s, then 0 V.
    for (int n = 0; n < 4; ++n) {
      REQUIRE(driver.write(1.0) == IoStatus::ok);
      REQUIRE(driver.read().status == IoStatus::ok);
    }
    REQUIRE(driver.write(0.0) == IoStatus::ok);
    const Reading after = driver.read();
    REQUIRE(after.status == IoStatus::ok);
    const double moved = after.value - before.value;
    MESSAGE(name << ": reading moved " << moved << " rad, the motor " << fake::angle() << " rad");
    if (k.direction == 0) CHECK(std::abs(moved) < 1e-3);
    else CHECK(moved * k.direction > 0.05);
    CHECK((std::abs(fake::angle()) > 0.05) == k.plant_moves);
  }
}

TEST_CASE("fake board: below the break-away voltage the motor does not turn") {
  Rig rig;
  fake::board().breakaway_volts = 0.3;
  ComediDriver driver(rig_config());
  driver.configure();
  driver.activate();
  (void)driver.read();
  for (int n = 0; n < 10; ++n) {
    REQUIRE(driver.write(0.25) == IoStatus::ok);
    (void)driver.read();
  }
  CHECK(fake::angle() == 0.0);
  for (int n = 0; n < 10; ++n) {
    REQUIRE(driver.write(0.5) == IoStatus::ok);
    (void)driver.read();
  }
  CHECK(fake::angle() > 0.05);
}

// ---------------------------------------------------------------------------------------------
// configure(): the healthy paths.

TEST_CASE("configure: zero first, then the calibrated zero, both subdevices locked, and a description") {
  Rig rig;
  ComediDriver driver(rig_config());
  REQUIRE_NOTHROW(driver.configure());
  const Session s = last_session();
  REQUIRE(s.opened);
  CHECK_FALSE(s.closed);
  REQUIRE(s.ao_writes.size() == 2);
  CHECK(s.ao_writes[0].code == kNominalZero);  // from the range alone, before the file is read
  CHECK(s.ao_writes[1].code == fake::ao_calibrated_code(0.0, 0));
  CHECK(s.ao_writes[1].error == 0);
  // The lock comes before the first write: nobody else can take the DAC in between.
  const auto all = fake::events();
  std::size_t lock_ao = 0, first_write = 0;
  for (std::size_t i = 0; i < all.size(); ++i) {
    if (all[i].kind == fake::EventKind::lock && all[i].subdevice == 1 && lock_ao == 0) lock_ao = i;
    if (all[i].kind == fake::EventKind::write && first_write == 0) first_write = i;
  }
  CHECK(lock_ao < first_write);
  CHECK(fake::locked(0));
  CHECK(fake::locked(1));
  CHECK(std::abs(fake::dac_volts(0)) < 20.0 / 65535);  // calibrated: within an LSB of 0 V
  CHECK(driver.last_errno() == 0);

  const std::string d = driver.description();
  MESSAGE(d);
  CHECK(d == "comedi /dev/comedi0 (ni_pcimio pci-6251): ai subdevice 0 channel 0 range 0 [-10, 10] V ground, "
             "soft-calibrated; ao subdevice 1 channel 0 range 0 [-10, 10] V ground, soft-calibrated, clamped to "
             "[-4, 4] V; calibration file " + rig.calibration);
  REQUIRE(driver.signal_path().has_value());
  CHECK(driver.signal_path()->input().calibrated());
  CHECK(driver.signal_path()->output().calibrated());
}

TEST_CASE("configure: calibration none runs on the nominal range and says so") {
  Rig rig;
  ComediConfig config = rig_config();
  config.calibration = ComediCalibration::none;
  std::filesystem::remove(rig.calibration);  // not needed, not read
  ComediDriver driver(config);
  REQUIRE_NOTHROW(driver.configure());
  const Session s = last_session();
  REQUIRE(s.ao_writes.size() == 2);
  CHECK(s.ao_writes[0].code == kNominalZero);
  CHECK(s.ao_writes[1].code == kNominalZero);
  // The "0 V" output creeps by the DAC offset: what calibration is for.
  CHECK(std::abs(fake::dac_volts(0) - 0.04) < 0.001);
  const std::string d = driver.description();
  CHECK(contains(d, "ai subdevice 0 channel 0 range 0 [-10, 10] V ground, nominal range, uncalibrated;"));
  CHECK(contains(d, "ao subdevice 1 channel 0 range 0 [-10, 10] V ground, nominal range, uncalibrated, clamped"));
  CHECK(contains(d, "; nominal range, uncalibrated: calibration none"));
  CHECK_FALSE(driver.signal_path()->input().calibrated());
}

TEST_CASE("configure: auto on a hardware-calibrated board needs no file, and soft refuses it") {
  Rig rig;
  fake::board().soft_calibrated = false;
  fake::board().calibration_path = (rig.dir / "missing").string();
  {
    ComediDriver driver(rig_config());
    REQUIRE_NOTHROW(driver.configure());
    CHECK(contains(driver.description(), "nominal range (hardware calibration)"));
    CHECK(contains(driver.description(), "; no software-calibrated subdevice, no calibration file"));
  }

  ComediConfig config = rig_config();
  config.calibration = ComediCalibration::soft;
  ComediDriver soft(config);
  const std::string message = refusal(soft);
  CHECK(message == "comedi.calibration soft: subdevice 0 of /dev/comedi0 (ai) is not software-calibrated; "
                   "use auto or none");
  check_ends_at_zero(soft, message, kNominalZero);
}

TEST_CASE("configure: the calibrated and the nominal conversion differ by the board's raw errors") {
  for (ComediCalibration calibration : {ComediCalibration::automatic, ComediCalibration::none}) {
    const bool calibrated = calibration == ComediCalibration::automatic;
    CAPTURE(calibrated);
    Rig rig;
    ComediConfig config = loopback_config();
    config.calibration = calibration;
    ComediDriver driver(config);
    REQUIRE_NOTHROW(driver.configure());
    driver.activate();
    double worst = 0.0;
    for (double volts : {-7.5, -2.0, 0.0, 1.0, 2.0, 6.0}) {
      REQUIRE(driver.write(volts) == IoStatus::ok);
      const double at_pin = fake::dac_volts(0);
      const Reading r = driver.read();
      REQUIRE(r.status == IoStatus::ok);
      if (calibrated) {
        CHECK(std::abs(at_pin - volts) <= 0.5 * 20.0 / 65535 + 1e-9);  // the DAC puts out what was asked
        CHECK(std::abs(r.value - at_pin) <= 20.0 / 65535);              // the ADC reads what is there
      }
      worst = std::max(worst, std::abs(r.value - volts));
    }
    MESSAGE(std::string(calibrated ? "calibrated" : "nominal") << ": worst loopback error " << worst << " V");
    if (calibrated) CHECK(worst < 1e-3);
    else CHECK(worst > 0.02);
  }
}

TEST_CASE("configure: a second call reopens, and the first session ends at the zero code") {
  Rig rig;
  ComediDriver driver(rig_config());
  driver.configure();
  driver.activate();
  REQUIRE(driver.write(5.0) == IoStatus::ok);
  driver.configure();
  CHECK(fake::open_handles() == 1);
  const auto writes = fake::events(fake::EventKind::write);
  // 2 (configure) + 1 (activate) + 1 (5 V) + 1 (zero before the close) + 2 (configure again).
  REQUIRE(writes.size() == 7);
  CHECK(writes[4].code == fake::ao_calibrated_code(0.0, 0));
  CHECK(writes[5].code == kNominalZero);
}

// ---------------------------------------------------------------------------------------------
// configure(): every refusal ends at the zero code known so far, and closes the device.

TEST_CASE("refused: a missing device, a file that is not Comedi, no permission") {
  Rig rig;
  ComediConfig config = rig_config();
  config.device = "/dev/comedi7";
  ComediDriver missing(config);
  std::string message = refusal(missing);
  CHECK(message == "cannot open /dev/comedi7: No such file or directory");
  check_ends_at_zero(missing, message, std::nullopt);

  fake::board().open_error = ENOENT;
  ComediDriver gone(rig_config());
  message = refusal(gone);
  CHECK(message == "cannot open /dev/comedi0: No such file or directory");

  fake::board().open_error = ENOTTY;
  ComediDriver not_comedi(rig_config());
  message = refusal(not_comedi);
  CHECK(message == "cannot open /dev/comedi0: Inappropriate ioctl for device (not a Comedi device)");
  config.device = "/dev/null";
  ComediDriver null_device(config);
  CHECK(refusal(null_device) == "cannot open /dev/null: Inappropriate ioctl for device (not a Comedi device)");

  fake::board().open_error = EACCES;
  ComediDriver no_access(rig_config());
  message = refusal(no_access);
  CHECK(message == "cannot open /dev/comedi0: Permission denied (add the user to group iocard: sudo adduser $USER "
                   "iocard, then log in again)");
  CHECK(fake::events().empty());  // nothing was ever opened
}

TEST_CASE("refused: subdevices, channels and ranges the board does not have") {
  struct Case {
    const char* what;
    void (*apply)(ComediConfig&);
    const char* message;
    std::optional<lsampl_t> zero;  // the last AO code: none if the AO channel was never found
  };
  const std::optional<lsampl_t> none;
  const Case cases[] = {
      {"ai subdevice of another type", [](ComediConfig& c) { c.ai.subdevice = 2; },
       "comedi.ai.subdevice 2 of /dev/comedi0 is not an analog input subdevice", kNominalZero},
      {"ai subdevice past the end", [](ComediConfig& c) { c.ai.subdevice = 20; },
       "comedi.ai.subdevice 20 must be < 14, the subdevices of /dev/comedi0", kNominalZero},
      {"ao subdevice of another type", [](ComediConfig& c) { c.ao.subdevice = 0; },
       "comedi.ao.subdevice 0 of /dev/comedi0 is not an analog output subdevice", none},
      {"ai channel", [](ComediConfig& c) { c.ai.channel = 16; },
       "comedi.ai.channel 16 must be < 16, the channels of subdevice 0 of /dev/comedi0", kNominalZero},
      {"ao channel", [](ComediConfig& c) { c.ao.channel = 2; },
       "comedi.ao.channel 2 must be < 2, the channels of subdevice 1 of /dev/comedi0", none},
      {"ai range", [](ComediConfig& c) { c.ai.range = 7; },
       "comedi.ai.range 7 must be < 7, the ranges of subdevice 0 of /dev/comedi0", kNominalZero},
      {"ao range", [](ComediConfig& c) { c.ao.range = 3; },
       "comedi.ao.range 3 must be < 3, the ranges of subdevice 1 of /dev/comedi0", kNominalZero},
      {"ao external range", [](ComediConfig& c) { c.ao.range = 2; },
       "comedi.ao.range 2 of subdevice 1 of /dev/comedi0 is not a fixed voltage range (an external reference "
       "scales it)",
       kNominalZero},
      {"ao aref the AO lacks", [](ComediConfig& c) { c.ao.aref = ComediAref::diff; },
       "comedi.ao.aref diff is not supported by subdevice 1 of /dev/comedi0", kNominalZero},
      {"ao channel 1 has its own zero", [](ComediConfig& c) {
         c.ao.channel = 1;
         c.ai.range = 9;
       },
       "comedi.ai.range 9 must be < 7, the ranges of subdevice 0 of /dev/comedi0", kNominalZero},
  };
  for (const Case& k : cases) {
    const std::string what = k.what;
    CAPTURE(what);
    Rig rig;
    ComediConfig config = rig_config();
    k.apply(config);
    ComediDriver driver(config);
    const std::string message = refusal(driver);
    CHECK(message == k.message);
    check_ends_at_zero(driver, message, k.zero);
    if (k.zero) {
      // A refused AO range still gets 0 V, through the first fixed range (range 0).
      const Session s = last_session();
      CHECK(s.ao_writes.back().range == (config.ao.range < 2 ? static_cast<unsigned>(config.ao.range) : 0u));
      CHECK(s.ao_writes.back().aref == AREF_GROUND);
      CHECK(s.ao_writes.back().error == 0);
      CHECK(std::abs(fake::dac_volts(static_cast<unsigned>(config.ao.channel)) - 0.04) < 0.001);  // nominal 0 V
    }
  }
}

TEST_CASE("refused: unsafe references") {
  Rig rig;
  // aref other: the internal calibration source, refused before the device is opened.
  ComediConfig config = rig_config();
  config.ai.aref = ComediAref::other;
  ComediDriver other(config);
  std::string message = refusal(other);
  CHECK(message == "comedi.ai.aref other is refused: on NI boards it selects the internal calibration source, not "
                   "the input pin (use ground, common or diff)");
  check_ends_at_zero(other, message, std::nullopt);
  CHECK(fake::events().empty());

  // diff on AI 8-15: no pair on a 6251.
  for (int channel : {8, 11, 15}) {
    CAPTURE(channel);
    config = rig_config();
    config.ai.aref = ComediAref::diff;
    config.ai.channel = channel;
    ComediDriver diff(config);
    message = refusal(diff);
    CHECK(message == "comedi.ai.channel " + std::to_string(channel) +
                         " with comedi.ai.aref diff: on NI boards AI n pairs with AI n+8 only for n % 16 < 8; wire "
                         "the sensor to AI " + std::to_string(channel - 8) + " (+) and AI " + std::to_string(channel) +
                         " (-) and set channel " + std::to_string(channel - 8));
    check_ends_at_zero(diff, message, kNominalZero);  // refused before the calibration is read
  }
  // AI 0-7 in diff, and AI 8-15 single-ended, are fine.
  for (auto [channel, aref] : {std::pair{0, ComediAref::diff}, std::pair{7, ComediAref::diff},
                               std::pair{8, ComediAref::ground}, std::pair{15, ComediAref::common}}) {
    CAPTURE(channel);
    config = rig_config();
    config.ai.channel = channel;
    config.ai.aref = aref;
    ComediDriver fine(config);
    CHECK_NOTHROW(fine.configure());
  }
  // The pairing rule is NI's; another driver's board decides for itself.
  fake::board().driver_name = "other_daq";
  config = rig_config();
  config.calibration = ComediCalibration::none;
  config.ai.aref = ComediAref::diff;
  config.ai.channel = 9;
  ComediDriver not_ni(config);
  CHECK_NOTHROW(not_ni.configure());
}

TEST_CASE("refused: comedi_get_subdevice_flags returns -1") {
  for (int subdevice : {0, 1}) {
    CAPTURE(subdevice);
    Rig rig;
    fake::board().flags_error = subdevice;
    ComediDriver driver(rig_config());
    const std::string message = refusal(driver);
    CHECK(message == "cannot read the flags of subdevice " + std::to_string(subdevice) +
                         " of /dev/comedi0: No such device");
    check_ends_at_zero(driver, message, kNominalZero);
  }
}

TEST_CASE("refused: a missing, unreadable or foreign calibration file, unless calibration is none") {
  const std::string remedy =
      ": run `sudo comedi_soft_calibrate -f /dev/comedi0` with the amplifier off (docs/comedi.md), or set "
      "\"calibration\": \"none\" to run on the nominal range, uncalibrated";
  struct Case {
    const char* what;
    std::string (*prepare)(const Rig&);  // returns the file's path
    const char* problem;                 // after "comedi.calibration auto: " and the path
  };
  const Case cases[] = {
      {"missing", [](const Rig& r) { return (r.dir / "missing").string(); }, " does not exist"},
      {"a directory", [](const Rig& r) { return r.dir.string(); }, " is not a regular file"},
      {"not a calibration file", [](const Rig& r) { return r.file("garbage", "this is { not [ a calibration\n"); },
       " is not a comedilib calibration file"},
      {"empty", [](const Rig& r) { return r.file("empty", ""); }, " is not a comedilib calibration file"},
      {"another board's",
       [](const Rig& r) {
         fake::Board other = fake::board();
         other.board_name = "pci-6221";
         const std::string path = (r.dir / "ni_pcimio_pci-6221_comedi0").string();
         fake::write_calibration_file(path, other);
         return path;
       },
       " is for ni_pcimio pci-6221, not ni_pcimio pci-6251"},
  };
  for (const Case& k : cases) {
    const std::string what = k.what;
    CAPTURE(what);
    for (bool default_path : {true, false}) {
      CAPTURE(default_path);
      Rig rig;
      const std::string path = k.prepare(rig);
      ComediConfig config = rig_config();
      if (default_path) fake::board().calibration_path = path;
      else config.calibration_file = path;
      ComediDriver driver(config);
      const std::string message = refusal(driver);
      CHECK(message == "comedi.calibration auto: calibration file " + path + k.problem + remedy);
      check_ends_at_zero(driver, message, kNominalZero);

      // The same rig with "calibration": "none" runs, and says it is uncalibrated.
      config.calibration = ComediCalibration::none;
      config.calibration_file.clear();
      ComediDriver uncalibrated(config);
      CHECK_NOTHROW(uncalibrated.configure());
      CHECK(contains(uncalibrated.description(), "nominal range, uncalibrated: calibration none"));
    }
  }
  // soft says so in its messages too.
  Rig rig;
  fake::board().calibration_path = (rig.dir / "missing").string();
  ComediConfig config = rig_config();
  config.calibration = ComediCalibration::soft;
  ComediDriver soft(config);
  CHECK(refusal(soft).rfind("comedi.calibration soft: calibration file " + (rig.dir / "missing").string() +
                                " does not exist: run `sudo comedi_soft_calibrate",
                            0) == 0);
}

TEST_CASE("refused: calibration files with a missing, infinite or implausible polynomial") {
  const std::string head = "{ driver_name => \"ni_pcimio\", board_name => \"pci-6251\", calibrations => [ ";
  const std::string ai0 = "{ subdevice => 0, channels => [], ranges => [0,], arefs => [], caldacs => [], "
                          "softcal_to_phys => { expansion_origin => 3.27675e+04, "
                          "coefficients => [0.001, 3.0518e-04,], }, }, ";
  struct Case {
    const char* what;
    std::string text;
    std::string message;  // after "comedi.calibration auto: calibration file PATH"
  };
  const Case cases[] = {
      {"no ao entry", head + ai0 + "], }",
       " has no polynomial for ao subdevice 1 of /dev/comedi0 channel 0 range 0: run `sudo comedi_soft_calibrate"},
      {"no ai entry for the range",
       head + "{ subdevice => 0, channels => [], ranges => [1,], softcal_to_phys => { expansion_origin => 0, "
              "coefficients => [-5.0, 1.5259e-04,], }, }, ], }",
       " has no polynomial for ai subdevice 0 of /dev/comedi0 channel 0 range 0: run `sudo comedi_soft_calibrate"},
      {"an infinite coefficient",
       head + "{ subdevice => 0, channels => [], ranges => [0,], softcal_to_phys => { expansion_origin => 0, "
              "coefficients => [-10.0, 1.0e999,], }, }, ], }",
       ": the ai polynomial for range 0: comedi: calibration polynomial is not finite"},
      {"a gain 50 % off",
       head + "{ subdevice => 0, channels => [], ranges => [0,], softcal_to_phys => { expansion_origin => 3.27675e+04, "
              "coefficients => [0, 4.5777e-04,], }, }, ], }",
       ": the ai polynomial for range 0 is 12.5 % of full scale from the nominal range at code 16383 (at most 2 %): "
       "the file is corrupt or for another board"},
  };
  for (const Case& k : cases) {
    const std::string what = k.what;
    CAPTURE(what);
    Rig rig;
    const std::string path = rig.file("cal", k.text);
    fake::board().calibration_path = path;
    ComediDriver driver(rig_config());
    const std::string message = refusal(driver);
    CAPTURE(message);
    CHECK(message.rfind("comedi.calibration auto: calibration file " + path + k.message, 0) == 0);
    check_ends_at_zero(driver, message, kNominalZero);
  }
  // An AO polynomial that puts "0 V" far from 0 V is refused, and the nominal zero stays.
  Rig rig;
  fake::Board bad = fake::board();
  bad.ao_offset = 0.08;  // 0.8 V: four times the tolerance
  fake::write_calibration_file(rig.calibration, bad);
  ComediDriver driver(rig_config());
  const std::string message = refusal(driver);
  CHECK(contains(message, "the ao polynomial for channel 0 range 0 is "));
  CHECK(contains(message, "(at most 2 %): the file is corrupt or for another board"));
  check_ends_at_zero(driver, message, kNominalZero);
}

TEST_CASE("refused: EBUSY on lock, and a DAC that cannot be written") {
  {
    Rig rig;
    fake::board().lock_busy = 1;  // another process holds the AO
    ComediDriver driver(rig_config());
    const std::string message = refusal(driver);
    CHECK(message == "cannot open /dev/comedi0: Device or resource busy (subdevice 1 is locked or in use by another "
                     "process)");
    check_ends_at_zero(driver, message, kNominalZero);
    // The zero was tried (best effort) and the kernel refused it: the other process owns the DAC.
    CHECK(last_session().ao_writes.back().error == EACCES);
  }
  {
    Rig rig;
    fake::board().lock_busy = 0;  // another process holds the AI: the AO is ours, and zeroed
    ComediDriver driver(rig_config());
    const std::string message = refusal(driver);
    CHECK(message == "cannot open /dev/comedi0: Device or resource busy (subdevice 0 is locked or in use by another "
                     "process)");
    check_ends_at_zero(driver, message, fake::ao_calibrated_code(0.0, 0));
    CHECK(last_session().ao_writes.back().error == 0);
  }
  {
    Rig rig;
    fake::board().write_error = EACCES;
    ComediDriver driver(rig_config());
    const std::string message = refusal(driver);
    CHECK(message == "cannot write 0 V to /dev/comedi0 ao subdevice 1 channel 0: Permission denied");
    check_ends_at_zero(driver, message, kNominalZero);
  }
  {
    Rig rig;
    fake::board().write_error = EIO;
    fake::board().write_error_after = 1;  // the nominal zero goes out, the calibrated one does not
    ComediDriver driver(rig_config());
    const std::string message = refusal(driver);
    CHECK(message == "cannot write 0 V to /dev/comedi0 ao subdevice 1 channel 0: Input/output error");
    check_ends_at_zero(driver, message, fake::ao_calibrated_code(0.0, 0));
  }
}

// ---------------------------------------------------------------------------------------------
// read() and write() faults: errno kept, 0 V written.

TEST_CASE("read() faults: io_error, the errno kept for the report, and 0 V") {
  for (int error : {ETIME, EIO, ENODEV, EACCES}) {
    CAPTURE(error);
    Rig rig;
    ComediDriver driver(rig_config());
    driver.configure();
    driver.activate();
    for (int n = 0; n < 3; ++n) {
      REQUIRE(driver.read().status == IoStatus::ok);
      REQUIRE(driver.write(5.0) == IoStatus::ok);
    }
    CHECK(driver.last_errno() == 0);
    fake::board().read_error = error;
    const Reading r = driver.read();
    CHECK(r.status == IoStatus::io_error);
    CHECK(r.value == 0.0);
    CHECK(driver.last_errno() == error);
    CHECK(ComediDriver::error_text(driver.last_errno()) == std::strerror(error));
    const auto writes = fake::events(fake::EventKind::write);
    CHECK(writes.back().code == fake::ao_calibrated_code(0.0, 0));  // the driver zeroed the DAC itself
    CHECK(std::abs(fake::dac_volts(0)) < 20.0 / 65535);
    // It stays until the next failure, and a later configure() clears it.
    fake::board().read_error = 0;
    CHECK(driver.read().status == IoStatus::ok);
    CHECK(driver.last_errno() == error);
    driver.configure();
    CHECK(driver.last_errno() == 0);
  }
  CHECK(ComediDriver::error_text(ETIME) == "Timer expired");
}

TEST_CASE("write() faults: io_error, the errno kept, and 0 V tried again") {
  Rig rig;
  ComediDriver driver(rig_config());
  driver.configure();
  driver.activate();
  REQUIRE(driver.write(5.0) == IoStatus::ok);
  fake::board().write_error = EACCES;
  CHECK(driver.write(7.0) == IoStatus::io_error);
  CHECK(driver.last_errno() == EACCES);
  auto writes = fake::events(fake::EventKind::write);
  REQUIRE(writes.size() >= 2);
  CHECK(writes.back().code == fake::ao_calibrated_code(0.0, 0));  // the retry is the zero code
  CHECK(writes.back().error == EACCES);
  // A transient failure: the command is refused but the zero goes through.
  fake::board().write_error = EAGAIN;
  fake::board().write_error_after = fake::write_count();
  fake::board().write_error_count = 1;
  CHECK(driver.write(7.0) == IoStatus::io_error);
  CHECK(driver.last_errno() == EAGAIN);
  writes = fake::events(fake::EventKind::write);
  CHECK(writes.back().error == 0);
  CHECK(writes.back().code == fake::ao_calibrated_code(0.0, 0));
  CHECK(std::abs(fake::dac_volts(0)) < 20.0 / 65535);
  // An inactive driver makes no call and keeps the errno.
  driver.deactivate();
  fake::board().write_error = 0;
  CHECK(driver.write(1.0) == IoStatus::io_error);
  CHECK(driver.last_errno() == EAGAIN);
}

TEST_CASE("deactivate() and the destructor leave the zero code, then close") {
  Rig rig;
  {
    ComediDriver driver(rig_config());
    driver.configure();
    driver.activate();
    REQUIRE(driver.write(8.0) == IoStatus::ok);
    CHECK(std::abs(fake::dac_volts(0) - 3.2) < 1e-3);  // 8 V at the motor over the amplifier's 2.5
    driver.deactivate();
    CHECK(fake::events(fake::EventKind::write).back().code == fake::ao_calibrated_code(0.0, 0));
    CHECK(driver.write(8.0) == IoStatus::io_error);  // inactive: nothing goes out
    CHECK(std::abs(fake::dac_volts(0)) < 20.0 / 65535);
    driver.activate();
    REQUIRE(driver.write(-8.0) == IoStatus::ok);
  }
  const Session s = last_session();
  CHECK(s.closed);
  CHECK(s.ao_writes.back().code == fake::ao_calibrated_code(0.0, 0));
  CHECK(fake::open_handles() == 0);
}

// ---------------------------------------------------------------------------------------------
// A closed loop through the emulated motor.

TEST_CASE("closed loop: the driver's read and write move the emulated motor to the setpoint") {
  for (ComediCalibration calibration : {ComediCalibration::automatic, ComediCalibration::none}) {
    const bool calibrated = calibration == ComediCalibration::automatic;
    CAPTURE(calibrated);
    Rig rig;
    ComediConfig config = rig_config();
    config.calibration = calibration;
    ComediDriver driver(config);
    driver.configure();
    driver.activate();
    const double Ts = fake::board().period_s;
    const double setpoint = 1.0;
    const double kp = 0.5;   // V/rad
    const double kd = 0.05;  // V s/rad
    double y_prev = 0.0;
    double y = 0.0;
    for (int n = 0; n < 200; ++n) {  // 10 s
      const Reading r = driver.read();
      REQUIRE(r.status == IoStatus::ok);
      y = r.value;
      const double u = kp * (setpoint - y) - kd * (y - y_prev) / Ts;
      y_prev = y;
      REQUIRE(driver.write(u) == IoStatus::ok);
    }
    MESSAGE(std::string(calibrated ? "calibrated" : "nominal") << ": motor at " << fake::angle() << " rad, reading "
                                                                << y << " rad, plant time " << fake::plant_time()
                                                                << " s");
    CHECK(fake::plant_time() == doctest::Approx(199 * Ts));
    CHECK(std::abs(fake::speed()) < 0.05);
    // Uncalibrated, "0 V" is the DAC offset, which the amplifier turns into a steady motor
    // voltage: a PD loop on an integrating plant settles off the setpoint by that over kp.
    const fake::Board& b = fake::board();
    const double creep = b.amplifier_gain * b.ao_offset * 10.0 / b.ao_gain;  // motor V at the "0 V" code
    CHECK(std::abs(y - setpoint - (calibrated ? 0.0 : creep / kp)) < 0.01);
    // Where the motor really is: calibrated, within a few LSB; nominal, off by the ADC errors.
    const double lsb_rad = 20.0 / 65535 / 3.0;
    if (calibrated) CHECK(std::abs(fake::angle() - y) < 3 * lsb_rad);
    else CHECK(std::abs(fake::angle() - y) > 5 * lsb_rad);
  }
}

// ---------------------------------------------------------------------------------------------
// docs/comedi.md's hardware checks (tests/drivers/hardware_checks.hpp), on the fake board.

TEST_CASE("the hardware checks of docs/comedi.md pass on the fake board: at rest, and the AO 0 -> AI 1 loopback") {
  for (ComediCalibration calibration : {ComediCalibration::automatic, ComediCalibration::none}) {
    CAPTURE(calibration == ComediCalibration::automatic);
    Rig rig;
    ComediConfig config;
    config.calibration = calibration;
    config.ai.aref = ComediAref::diff;
    hardware_checks::read_at_rest(config);
    CHECK(std::abs(fake::dac_volts(0)) < 0.05);  // 0 V (uncalibrated: the DAC offset)
    config.ai.channel = 1;
    hardware_checks::loopback(config);
    CHECK(last_session().ao_writes.back().code ==
          (calibration == ComediCalibration::none ? kNominalZero : fake::ao_calibrated_code(0.0, 0)));
  }
}
