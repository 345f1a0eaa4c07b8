#include "drivers/comedi/comedi_driver.hpp"

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <memory>
#include <utility>

namespace selftune {

const char* to_string(ComediAref aref) {
  switch (aref) {
    case ComediAref::ground: return "ground";
    case ComediAref::common: return "common";
    case ComediAref::diff: return "diff";
    case ComediAref::other: return "other";
  }
  return "?";
}

const char* to_string(ComediCalibration calibration) {
  switch (calibration) {
    case ComediCalibration::automatic: return "auto";
    case ComediCalibration::soft: return "soft";
    case ComediCalibration::none: return "none";
  }
  return "?";
}

std::optional<ComediAref> comedi_aref_from_string(const std::string& text) {
  for (ComediAref a : {ComediAref::ground, ComediAref::common, ComediAref::diff, ComediAref::other}) {
    if (text == to_string(a)) return a;
  }
  return std::nullopt;
}

std::optional<ComediCalibration> comedi_calibration_from_string(const std::string& text) {
  for (ComediCalibration c : {ComediCalibration::automatic, ComediCalibration::soft, ComediCalibration::none}) {
    if (text == to_string(c)) return c;
  }
  return std::nullopt;
}

namespace {

// Comedi indices are unsigned ints; these bounds only reject values no board has.
constexpr int kMaxSubdevice = 255;
constexpr int kMaxChannel = 65535;
constexpr int kMaxRange = 255;
constexpr double kMaxGain = 1e6;

// Appends rather than prepending "[" to a temporary: GCC 12 reports a false -Wrestrict there.
std::string format_range(const comedi_range& r) {
  std::string text = "[";
  text += detail::format_value(r.min);
  text += ", ";
  text += detail::format_value(r.max);
  text += "] V";
  return text;
}

std::optional<ValidationError> check_int(const std::string& field, int v, int lo, int hi) {
  if (v >= lo && v <= hi) return std::nullopt;
  return ValidationError{field, field + " " + std::to_string(v) + " must be in [" + std::to_string(lo) + ", " +
                                    std::to_string(hi) + "]"};
}

// A gain may be negative (it sets the direction) but not zero: the loop would see no plant.
std::optional<ValidationError> check_gain(const std::string& field, double v) {
  if (std::isfinite(v) && v != 0.0 && std::abs(v) <= kMaxGain) return std::nullopt;
  return ValidationError{field, field + " " + detail::format_value(v) + " must be finite, nonzero and within +-1e6"};
}

std::optional<ValidationError> validate_channel(const ComediChannelConfig& c, const std::string& prefix) {
  if (auto e = check_int(prefix + "subdevice", c.subdevice, -1, kMaxSubdevice)) return e;
  if (auto e = check_int(prefix + "channel", c.channel, 0, kMaxChannel)) return e;
  if (auto e = check_int(prefix + "range", c.range, 0, kMaxRange)) return e;
  if (!comedi_aref_from_string(to_string(c.aref))) {
    return ValidationError{prefix + "aref", prefix + "aref must be ground, common or diff"};
  }
  if (c.aref == ComediAref::other) {
    // On NI boards AREF_OTHER reads the internal calibration source: the loop would see a
    // constant and drive the motor blind.
    return ValidationError{prefix + "aref", prefix + "aref other is refused: on NI boards it selects the internal " +
                                                "calibration source, not the input pin (use ground, common or diff)"};
  }
  return std::nullopt;
}

void check_polynomial(const comedi_polynomial_t& p, lsampl_t maxdata) {
  if (maxdata == 0) throw DriverError("comedi: maxdata 0, the channel has no resolution");
  // comedilib asserts on this; a corrupt calibration file must not abort the server.
  if (p.order >= COMEDI_MAX_NUM_POLYNOMIAL_COEFFICIENTS) {
    throw DriverError("comedi: calibration polynomial of order " + std::to_string(p.order) + ", at most " +
                      std::to_string(COMEDI_MAX_NUM_POLYNOMIAL_COEFFICIENTS - 1) + " is supported");
  }
  for (unsigned i = 0; i <= p.order; ++i) {
    if (!std::isfinite(p.coefficients[i])) throw DriverError("comedi: calibration polynomial is not finite");
  }
  if (!std::isfinite(p.expansion_origin)) throw DriverError("comedi: calibration polynomial is not finite");
}

void check_linear(const comedi_range& range, lsampl_t maxdata) {
  if (maxdata == 0) throw DriverError("comedi: maxdata 0, the channel has no resolution");
  if (!(range.max > range.min)) {
    throw DriverError("comedi: empty range " + format_range(range));
  }
}

// The same sum, in the same order, as comedilib's apply_polynomial, so the results are
// bit-identical to comedi_to_physical / comedi_from_physical.
double apply_polynomial(const comedi_polynomial_t& p, double x) noexcept {
  double value = 0.0;
  double term = 1.0;
  for (unsigned i = 0; i <= p.order; ++i) {
    value += p.coefficients[i] * term;
    term *= x - p.expansion_origin;
  }
  return value;
}

lsampl_t clamp_code(double code, lsampl_t maxdata, bool round_half_up) noexcept {
  if (!(code > 0.0)) return 0;  // also NaN
  if (code >= static_cast<double>(maxdata)) return maxdata;
  // comedi_from_phys rounds with floor(s + 0.5), comedi_from_physical with nearbyint.
  return static_cast<lsampl_t>(round_half_up ? std::floor(code + 0.5) : std::nearbyint(code));
}

}  // namespace

std::optional<ValidationError> ComediConfig::validate(const std::string& prefix) const {
  if (device.empty()) return ValidationError{prefix + "device", prefix + "device must not be empty"};
  if (auto e = validate_channel(ai, prefix + "ai.")) return e;
  if (auto e = validate_channel(ao, prefix + "ao.")) return e;
  if (auto e = check_gain(prefix + "sensor_gain", sensor_gain)) return e;
  if (auto e = detail::check_range(prefix + "sensor_offset", sensor_offset, -1e4, 1e4, true, true)) return e;
  if (auto e = check_gain(prefix + "actuator_gain", actuator_gain)) return e;
  if (auto e = detail::check_range(prefix + "output_limit", output_limit, 0.0, 1e3, false, true)) return e;
  if (!comedi_calibration_from_string(to_string(calibration))) {
    return ValidationError{prefix + "calibration", prefix + "calibration must be auto, soft or none"};
  }
  if (calibration == ComediCalibration::none && !calibration_file.empty()) {
    return ValidationError{prefix + "calibration_file",
                           prefix + "calibration_file is set but " + prefix + "calibration is none"};
  }
  return std::nullopt;
}

// ---------------------------------------------------------------------------------------------

ComediInputConverter ComediInputConverter::linear(const comedi_range& range, lsampl_t maxdata) {
  check_linear(range, maxdata);
  ComediInputConverter c;
  c.range_ = range;
  c.maxdata_ = maxdata;
  return c;
}

ComediInputConverter ComediInputConverter::polynomial(const comedi_polynomial_t& to_physical,
                                                      const comedi_range& range, lsampl_t maxdata) {
  check_polynomial(to_physical, maxdata);
  ComediInputConverter c;
  c.calibrated_ = true;
  c.range_ = range;
  c.polynomial_ = to_physical;
  c.maxdata_ = maxdata;
  return c;
}

double ComediInputConverter::to_volts(lsampl_t code) const noexcept {
  if (calibrated_) return apply_polynomial(polynomial_, static_cast<double>(code));
  // comedi_to_phys's order of operations, for bit-identical results.
  double x = static_cast<double>(code);
  x /= static_cast<double>(maxdata_);
  x *= range_.max - range_.min;
  x += range_.min;
  return x;
}

ComediOutputConverter ComediOutputConverter::linear(const comedi_range& range, lsampl_t maxdata) {
  check_linear(range, maxdata);
  ComediOutputConverter c;
  c.range_ = range;
  c.maxdata_ = maxdata;
  return c;
}

ComediOutputConverter ComediOutputConverter::polynomial(const comedi_polynomial_t& from_physical,
                                                        const comedi_range& range, lsampl_t maxdata) {
  check_polynomial(from_physical, maxdata);
  ComediOutputConverter c;
  c.calibrated_ = true;
  c.range_ = range;
  c.polynomial_ = from_physical;
  c.maxdata_ = maxdata;
  return c;
}

lsampl_t ComediOutputConverter::to_code(double volts) const noexcept {
  if (std::isnan(volts)) volts = 0.0;
  if (calibrated_) return clamp_code(apply_polynomial(polynomial_, volts), maxdata_, false);
  const double s = (volts - range_.min) / (range_.max - range_.min) * static_cast<double>(maxdata_);
  return clamp_code(s, maxdata_, true);
}

// ---------------------------------------------------------------------------------------------

ComediSignalPath::ComediSignalPath(const ComediConfig& config, const ComediInputConverter& input,
                                   const ComediOutputConverter& output)
    : input_(input),
      output_(output),
      sensor_gain_(config.sensor_gain),
      sensor_offset_(config.sensor_offset),
      actuator_gain_(config.actuator_gain),
      dac_min_(std::max(output.range().min, -config.output_limit)),
      dac_max_(std::min(output.range().max, config.output_limit)) {
  if (!(dac_min_ <= dac_max_)) {
    throw DriverError("comedi.output_limit " + detail::format_value(config.output_limit) +
                      " V leaves nothing of the AO range " + format_range(output.range()));
  }
}

Reading ComediSignalPath::reading(lsampl_t code) const noexcept {
  if (input_.out_of_range(code)) return {IoStatus::out_of_range, 0.0};
  const double angle = sensor_gain_ * input_.to_volts(code) + sensor_offset_;
  if (!std::isfinite(angle)) return {IoStatus::not_finite, 0.0};
  return {IoStatus::ok, angle};
}

ComediCommand ComediSignalPath::command(double motor_volts) const noexcept {
  ComediCommand c;
  double dac = motor_volts / actuator_gain_;
  if (!std::isfinite(dac)) {
    c.status = IoStatus::not_finite;
    dac = 0.0;
  }
  c.dac_volts = std::clamp(dac, dac_min_, dac_max_);
  c.code = output_.to_code(c.dac_volts);
  return c;
}

// ---------------------------------------------------------------------------------------------

namespace {

std::string error_string(int error_number) {
  const char* text = comedi_strerror(error_number);
  return text != nullptr ? text : std::strerror(error_number);
}

std::string comedi_error_text() { return error_string(comedi_errno()); }

std::string or_unknown(const char* text) { return text != nullptr ? text : "?"; }

unsigned aref_value(ComediAref aref) {
  switch (aref) {
    case ComediAref::ground: return AREF_GROUND;
    case ComediAref::common: return AREF_COMMON;
    case ComediAref::diff: return AREF_DIFF;
    case ComediAref::other: return AREF_OTHER;
  }
  return AREF_GROUND;
}

int aref_flag(ComediAref aref) {
  switch (aref) {
    case ComediAref::ground: return SDF_GROUND;
    case ComediAref::common: return SDF_COMMON;
    case ComediAref::diff: return SDF_DIFF;
    case ComediAref::other: return SDF_OTHER;
  }
  return SDF_GROUND;
}

// External-reference ranges scale with a voltage the driver cannot read.
bool fixed_volts(const comedi_range& r) { return (r.unit & RF_EXTERNAL) == 0 && (r.unit & 0xff) == UNIT_volt; }

// The NI E- and M-series drivers (ni_pcimio, ni_atmio, ni_mio_cs) share the differential pairing.
bool ni_mio_driver(const std::string& driver_name) {
  return driver_name.rfind("ni_", 0) == 0 && driver_name.find("mio") != std::string::npos;
}

struct CalibrationFree {
  void operator()(comedi_calibration_t* c) const noexcept { comedi_cleanup_calibration(c); }
};
using CalibrationPtr = std::unique_ptr<comedi_calibration_t, CalibrationFree>;

/// Where the 0 V code goes, as far as configure() has learned.
struct ZeroTarget {
  bool known = false;
  unsigned subdevice = 0;
  unsigned channel = 0;
  unsigned range = 0;
  unsigned aref = AREF_GROUND;
  lsampl_t code = 0;
};

int write_code(comedi_t* dev, const ZeroTarget& t) noexcept {
  return comedi_data_write(dev, t.subdevice, t.channel, t.range, t.aref, t.code);
}

/// Owns the handle during configure(): whichever way configure() leaves early, the 0 V code
/// known so far goes out (best effort) before the device is closed.
class OpenDevice {
 public:
  explicit OpenDevice(comedi_t* dev) : dev_(dev) {}
  ~OpenDevice() {
    if (dev_ == nullptr) return;
    if (zero.known) (void)write_code(dev_, zero);
    comedi_close(dev_);  // also releases the subdevice locks
  }
  OpenDevice(const OpenDevice&) = delete;
  OpenDevice& operator=(const OpenDevice&) = delete;

  comedi_t* release() noexcept { return std::exchange(dev_, nullptr); }

  ZeroTarget zero;

 private:
  comedi_t* dev_;
};

std::string where(unsigned subdevice, const std::string& device) {
  return "subdevice " + std::to_string(subdevice) + " of " + device;
}

unsigned resolve_subdevice(comedi_t* dev, const std::string& device, const ComediChannelConfig& c, int type,
                           const std::string& field, const char* kind) {
  const int n_subdevices = comedi_get_n_subdevices(dev);
  if (n_subdevices < 0) throw DriverError("cannot read the subdevices of " + device + ": " + comedi_error_text());
  int subdevice = c.subdevice;
  if (subdevice < 0) {
    subdevice = comedi_find_subdevice_by_type(dev, type, 0);
    if (subdevice < 0) throw DriverError(device + " has no " + kind + " subdevice (" + field + "subdevice)");
  } else if (subdevice >= n_subdevices) {
    throw DriverError(field + "subdevice " + std::to_string(subdevice) + " must be < " +
                      std::to_string(n_subdevices) + ", the subdevices of " + device);
  } else {
    const int actual = comedi_get_subdevice_type(dev, static_cast<unsigned>(subdevice));
    if (actual < 0) {
      throw DriverError("cannot read the type of " + where(static_cast<unsigned>(subdevice), device) + ": " +
                        comedi_error_text());
    }
    if (actual != type) {
      throw DriverError(field + "subdevice " + std::to_string(subdevice) + " of " + device + " is not an " + kind +
                        " subdevice");
    }
  }
  return static_cast<unsigned>(subdevice);
}

unsigned check_channel(comedi_t* dev, const std::string& device, unsigned subdevice, const ComediChannelConfig& c,
                       const std::string& field) {
  const int n_channels = comedi_get_n_channels(dev, subdevice);
  if (n_channels < 0) {
    throw DriverError("cannot read the channels of " + where(subdevice, device) + ": " + comedi_error_text());
  }
  if (c.channel >= n_channels) {
    throw DriverError(field + "channel " + std::to_string(c.channel) + " must be < " + std::to_string(n_channels) +
                      ", the channels of " + where(subdevice, device));
  }
  return static_cast<unsigned>(c.channel);
}

/// The nominal 0 V code of an AO channel, from its range alone: through the configured range
/// if it is a fixed-voltage one that contains 0 V, else through the first such range, so
/// that a range configure() goes on to refuse still leaves the DAC at 0 V. Unknown if the
/// channel has none.
ZeroTarget nominal_zero(comedi_t* dev, unsigned subdevice, unsigned channel, const ComediChannelConfig& c) {
  ZeroTarget t;
  const lsampl_t maxdata = comedi_get_maxdata(dev, subdevice, channel);
  const int n_ranges = comedi_get_n_ranges(dev, subdevice, channel);
  if (maxdata == 0 || n_ranges <= 0) return t;
  auto usable = [&](int index) -> const comedi_range* {
    const comedi_range* r = comedi_get_range(dev, subdevice, channel, static_cast<unsigned>(index));
    if (r == nullptr || !fixed_volts(*r) || !(r->min <= 0.0 && r->max >= 0.0 && r->max > r->min)) return nullptr;
    return r;
  };
  int index = c.range < n_ranges && usable(c.range) != nullptr ? c.range : -1;
  for (int i = 0; index < 0 && i < n_ranges; ++i) {
    if (usable(i) != nullptr) index = i;
  }
  if (index < 0) return t;
  const int flags = comedi_get_subdevice_flags(dev, subdevice);
  const bool aref_ok = c.aref != ComediAref::other && flags >= 0 && (flags & aref_flag(c.aref)) != 0;
  t.known = true;
  t.subdevice = subdevice;
  t.channel = channel;
  t.range = static_cast<unsigned>(index);
  t.aref = aref_ok ? aref_value(c.aref) : AREF_GROUND;
  t.code = ComediOutputConverter::linear(*usable(index), maxdata).to_code(0.0);
  return t;
}

/// What configure() learned about one channel.
struct ChannelInfo {
  unsigned subdevice = 0;
  unsigned channel = 0;
  int flags = 0;
  comedi_range range{};
  lsampl_t maxdata = 0;
};

ChannelInfo look_up_channel(comedi_t* dev, const std::string& device, unsigned subdevice, unsigned channel,
                            const ComediChannelConfig& c, const std::string& field, const std::string& driver_name) {
  ChannelInfo info;
  info.subdevice = subdevice;
  info.channel = channel;
  const std::string at = where(subdevice, device);
  const int n_ranges = comedi_get_n_ranges(dev, subdevice, channel);
  if (n_ranges < 0) throw DriverError("cannot read the ranges of " + at + ": " + comedi_error_text());
  if (c.range >= n_ranges) {
    throw DriverError(field + "range " + std::to_string(c.range) + " must be < " + std::to_string(n_ranges) +
                      ", the ranges of " + at);
  }
  const comedi_range* range = comedi_get_range(dev, subdevice, channel, static_cast<unsigned>(c.range));
  if (range == nullptr) throw DriverError("cannot read " + field + "range of " + at + ": " + comedi_error_text());
  if (!fixed_volts(*range)) {
    throw DriverError(field + "range " + std::to_string(c.range) + " of " + at +
                      " is not a fixed voltage range (an external reference scales it)");
  }
  info.range = *range;
  info.maxdata = comedi_get_maxdata(dev, subdevice, channel);
  if (info.maxdata == 0) throw DriverError("cannot read maxdata of " + at + ": " + comedi_error_text());

  // -1 is comedilib's error return, not "every flag set".
  info.flags = comedi_get_subdevice_flags(dev, subdevice);
  if (info.flags < 0) throw DriverError("cannot read the flags of " + at + ": " + comedi_error_text());
  if ((info.flags & aref_flag(c.aref)) == 0) {
    throw DriverError(field + "aref " + to_string(c.aref) + " is not supported by " + at);
  }
  // On NI boards AI n is the + input of a pair only for n % 16 < 8 (AI 0-7 with AI 8-15,
  // AI 16-23 with AI 24-31, ...); AI 8-15 are the - inputs, not what the wiring meant.
  if (c.aref == ComediAref::diff && ni_mio_driver(driver_name) && c.channel % 16 >= 8) {
    throw DriverError(field + "channel " + std::to_string(c.channel) + " with " + field +
                      "aref diff: on NI boards AI n pairs with AI n+8 only for n % 16 < 8; wire the sensor to AI " +
                      std::to_string(c.channel - 8) + " (+) and AI " + std::to_string(c.channel) +
                      " (-) and set channel " + std::to_string(c.channel - 8));
  }
  return info;
}

// comedi_soft_calibrate corrects offsets of millivolts and gain errors of a fraction of a
// percent; a polynomial this far from the nominal range is another board's, or corrupt.
constexpr double kCalibrationTolerance = 0.02;  // of full scale

std::string percent(double fraction) { return detail::format_value(std::round(fraction * 1000.0) / 10.0) + " %"; }

void check_plausible(const ComediInputConverter& calibrated, const ChannelInfo& info, const std::string& what) {
  const auto nominal = ComediInputConverter::linear(info.range, info.maxdata);
  for (double fraction : {0.25, 0.5, 0.75}) {
    const auto code = static_cast<lsampl_t>(fraction * static_cast<double>(info.maxdata));
    const double error =
        std::abs(calibrated.to_volts(code) - nominal.to_volts(code)) / (info.range.max - info.range.min);
    if (!(error <= kCalibrationTolerance)) {
      throw DriverError(what + " is " + percent(error) + " of full scale from the nominal range at code " +
                        std::to_string(code) + " (at most " + percent(kCalibrationTolerance) +
                        "): the file is corrupt or for another board");
    }
  }
}

void check_plausible(const ComediOutputConverter& calibrated, const ChannelInfo& info, const std::string& what) {
  const auto nominal = ComediOutputConverter::linear(info.range, info.maxdata);
  for (double fraction : {0.25, 0.5, 0.75}) {
    const double volts = info.range.min + fraction * (info.range.max - info.range.min);
    const double codes = std::abs(static_cast<double>(calibrated.to_code(volts)) -
                                  static_cast<double>(nominal.to_code(volts)));
    const double error = codes / static_cast<double>(info.maxdata);
    if (!(error <= kCalibrationTolerance)) {
      throw DriverError(what + " is " + percent(error) + " of full scale from the nominal range at " +
                        detail::format_value(volts) + " V (at most " + percent(kCalibrationTolerance) +
                        "): the file is corrupt or for another board");
    }
  }
}

/// Parses the calibration file; every problem is an error that names the file and the remedy.
CalibrationPtr load_calibration(const std::string& path, const std::string& driver_name,
                                const std::string& board_name, const std::string& prefix, const std::string& remedy) {
  std::error_code ec;
  const auto status = std::filesystem::status(path, ec);
  if (status.type() == std::filesystem::file_type::not_found) {
    throw DriverError(prefix + "calibration file " + path + " does not exist" + remedy);
  }
  if (ec) throw DriverError(prefix + "cannot read calibration file " + path + ": " + ec.message() + remedy);
  if (status.type() != std::filesystem::file_type::regular) {
    throw DriverError(prefix + "calibration file " + path + " is not a regular file" + remedy);
  }
  // comedi_parse_calibration_file says only "NULL"; fopen says why.
  if (std::FILE* f = std::fopen(path.c_str(), "r")) {
    std::fclose(f);
  } else {
    const int err = errno;
    throw DriverError(prefix + "cannot read calibration file " + path + ": " + std::strerror(err) + remedy);
  }
  CalibrationPtr calibration(comedi_parse_calibration_file(path.c_str()));
  if (!calibration) {
    throw DriverError(prefix + "calibration file " + path + " is not a comedilib calibration file" + remedy);
  }
  // comedi_get_softcal_converter does not check this; another board's polynomials would be
  // silently wrong.
  if (or_unknown(calibration->driver_name) != driver_name || or_unknown(calibration->board_name) != board_name) {
    throw DriverError(prefix + "calibration file " + path + " is for " + or_unknown(calibration->driver_name) + " " +
                      or_unknown(calibration->board_name) + ", not " + driver_name + " " + board_name + remedy);
  }
  return calibration;
}

std::string busy_message(const std::string& device, unsigned subdevice, const std::string& error) {
  return "cannot open " + device + ": " + error + " (subdevice " + std::to_string(subdevice) +
         " is locked or in use by another process)";
}

std::string channel_text(const ChannelInfo& info, const ComediChannelConfig& c) {
  return "subdevice " + std::to_string(info.subdevice) + " channel " + std::to_string(info.channel) + " range " +
         std::to_string(c.range) + " " + format_range(info.range) + " " + to_string(c.aref);
}

}  // namespace

ComediDriver::ComediDriver(ComediConfig config)
    : config_(std::move(config)), description_("comedi " + config_.device + " (not configured)") {}

ComediDriver::~ComediDriver() {
  deactivate();
  close();
}

std::string ComediDriver::error_text(int error_number) { return error_string(error_number); }

void ComediDriver::close() noexcept {
  if (device_ != nullptr) comedi_close(device_);  // also releases the subdevice locks
  device_ = nullptr;
  path_.reset();
  active_ = false;
}

void ComediDriver::configure() {
  try {
    if (auto e = config_.validate()) throw DriverError(e->message);
    deactivate();
    close();
    last_errno_.store(0, std::memory_order_relaxed);
    configure_device();
  } catch (const DriverError& e) {
    description_ = "comedi " + config_.device + " (not configured: " + e.what() + ")";
    throw;
  }
}

void ComediDriver::configure_device() {
  const std::string& dev_name = config_.device;
  comedi_t* handle = comedi_open(dev_name.c_str());
  if (handle == nullptr) {
    const int err = comedi_errno();
    std::string message = "cannot open " + dev_name + ": " + error_string(err);
    if (err == ENOTTY) message += " (not a Comedi device)";
    if (err == EACCES) message += " (add the user to group iocard: sudo adduser $USER iocard, then log in again)";
    throw DriverError(message);
  }
  OpenDevice dev(handle);

  const std::string driver_name = or_unknown(comedi_get_driver_name(handle));
  const std::string board_name = or_unknown(comedi_get_board_name(handle));

  // Zero first. The DAC holds whatever the last process left (a crashed run, or
  // comedi_soft_calibrate's last calibration level of about +4 V), so the nominal 0 V code
  // goes out before anything that could fail: the calibration is not known yet.
  const unsigned ao_subdevice = resolve_subdevice(handle, dev_name, config_.ao, COMEDI_SUBD_AO, "comedi.ao.",
                                                  "analog output");
  const unsigned ao_channel = check_channel(handle, dev_name, ao_subdevice, config_.ao, "comedi.ao.");
  dev.zero = nominal_zero(handle, ao_subdevice, ao_channel, config_.ao);
  // Another process driving the same DAC would fight the loop; EBUSY here means one does.
  const bool ao_locked = comedi_lock(handle, ao_subdevice) == 0;
  const std::string lock_error = ao_locked ? std::string() : comedi_error_text();
  const bool zeroed = dev.zero.known && write_code(handle, dev.zero) >= 0;
  const std::string zero_error = zeroed            ? std::string()
                                 : dev.zero.known ? comedi_error_text()
                                                  : "no range of the channel contains 0 V";
  if (!ao_locked) throw DriverError(busy_message(dev_name, ao_subdevice, lock_error));
  const ChannelInfo ao =
      look_up_channel(handle, dev_name, ao_subdevice, ao_channel, config_.ao, "comedi.ao.", driver_name);
  const std::string ao_where = dev_name + " ao subdevice " + std::to_string(ao_subdevice) + " channel " +
                               std::to_string(ao_channel);
  if (!zeroed) throw DriverError("cannot write 0 V to " + ao_where + ": " + zero_error);

  const unsigned ai_subdevice = resolve_subdevice(handle, dev_name, config_.ai, COMEDI_SUBD_AI, "comedi.ai.",
                                                  "analog input");
  const unsigned ai_channel = check_channel(handle, dev_name, ai_subdevice, config_.ai, "comedi.ai.");
  const ChannelInfo ai =
      look_up_channel(handle, dev_name, ai_subdevice, ai_channel, config_.ai, "comedi.ai.", driver_name);

  // Calibration: each subdevice separately, since boards mix soft- and hardware-calibrated ones.
  const bool ai_soft_capable = (ai.flags & SDF_SOFT_CALIBRATED) != 0;
  const bool ao_soft_capable = (ao.flags & SDF_SOFT_CALIBRATED) != 0;
  const std::string mode = to_string(config_.calibration);
  const std::string prefix = "comedi.calibration " + mode + ": ";
  if (config_.calibration == ComediCalibration::soft) {
    for (const ChannelInfo* info : {&ai, &ao}) {
      if ((info->flags & SDF_SOFT_CALIBRATED) == 0) {
        throw DriverError(prefix + where(info->subdevice, dev_name) + " (" + (info == &ai ? "ai" : "ao") +
                          ") is not software-calibrated; use auto or none");
      }
    }
  }
  // Raw M-series codes carry offset and gain errors: the "0 V" output would creep by the DAC
  // offset and a sensor_gain measured in one state would be wrong in the other, so a soft-
  // calibrated board runs uncalibrated only when the config says so.
  const bool use_file = config_.calibration != ComediCalibration::none && (ai_soft_capable || ao_soft_capable);
  const std::string remedy = ": run `sudo comedi_soft_calibrate -f " + dev_name +
                             "` with the amplifier off (docs/comedi.md), or set \"calibration\": \"none\" "
                             "to run on the nominal range, uncalibrated";
  std::string file_path;
  CalibrationPtr calibration;
  if (use_file) {
    if (!config_.calibration_file.empty()) {
      file_path = config_.calibration_file;
    } else if (char* path = comedi_get_default_calibration_path(handle)) {
      file_path = path;
      std::free(path);  // allocated by comedilib with malloc
    } else {
      throw DriverError(prefix + "comedilib has no default calibration path for " + dev_name + " (" +
                        comedi_error_text() + "); set comedi.calibration_file" + remedy);
    }
    calibration = load_calibration(file_path, driver_name, board_name, prefix, remedy);
  }

  auto input = ComediInputConverter::linear(ai.range, ai.maxdata);
  auto output = ComediOutputConverter::linear(ao.range, ao.maxdata);
  auto polynomial = [&](const ChannelInfo& info, const ComediChannelConfig& c, comedi_conversion_direction direction,
                        const char* kind) {
    comedi_polynomial_t p{};
    if (comedi_get_softcal_converter(info.subdevice, info.channel, static_cast<unsigned>(c.range), direction,
                                     calibration.get(), &p) != 0) {
      throw DriverError(prefix + "calibration file " + file_path + " has no polynomial for " + kind + " " +
                        where(info.subdevice, dev_name) + " channel " + std::to_string(info.channel) + " range " +
                        std::to_string(c.range) + remedy);
    }
    return p;
  };
  const std::string in_file = prefix + "calibration file " + file_path + ": ";
  if (calibration && ai_soft_capable) {
    const std::string what = in_file + "the ai polynomial for range " + std::to_string(config_.ai.range);
    const comedi_polynomial_t p = polynomial(ai, config_.ai, COMEDI_TO_PHYSICAL, "ai");
    try {
      input = ComediInputConverter::polynomial(p, ai.range, ai.maxdata);
    } catch (const DriverError& e) {
      throw DriverError(what + ": " + e.what());
    }
    check_plausible(input, ai, what);
  }
  if (calibration && ao_soft_capable) {
    const std::string what = in_file + "the ao polynomial for channel " + std::to_string(ao_channel) + " range " +
                             std::to_string(config_.ao.range);
    const comedi_polynomial_t p = polynomial(ao, config_.ao, COMEDI_FROM_PHYSICAL, "ao");
    try {
      output = ComediOutputConverter::polynomial(p, ao.range, ao.maxdata);
    } catch (const DriverError& e) {
      throw DriverError(what + ": " + e.what());
    }
    check_plausible(output, ao, what);
  }
  ComediSignalPath path(config_, input, output);

  // The calibrated 0 V code replaces the nominal one, which is off by the DAC's offset.
  dev.zero = ZeroTarget{true, ao_subdevice, ao_channel, static_cast<unsigned>(config_.ao.range),
                        aref_value(config_.ao.aref), path.command(0.0).code};
  if (write_code(handle, dev.zero) < 0) {
    throw DriverError("cannot write 0 V to " + ao_where + ": " + comedi_error_text());
  }
  if (comedi_lock(handle, ai_subdevice) < 0) {
    throw DriverError(busy_message(dev_name, ai_subdevice, comedi_error_text()));
  }

  auto side = [&](const ChannelInfo& info, const ComediChannelConfig& c, bool soft_capable, bool calibrated) {
    std::string text = channel_text(info, c) + ", ";
    if (calibrated) text += "soft-calibrated";
    else if (soft_capable) text += "nominal range, uncalibrated";
    else text += "nominal range (hardware calibration)";
    return text;
  };
  std::string text = "comedi " + dev_name + " (" + driver_name + " " + board_name + "): ai ";
  text += side(ai, config_.ai, ai_soft_capable, input.calibrated());
  text += "; ao " + side(ao, config_.ao, ao_soft_capable, output.calibrated()) + ", clamped to ";
  text += format_range(comedi_range{path.dac_min(), path.dac_max(), UNIT_volt});
  if (calibration) {
    text += "; calibration file " + file_path;
  } else if (config_.calibration == ComediCalibration::none) {
    text += "; nominal range, uncalibrated: calibration none";
  } else {
    text += "; no software-calibrated subdevice, no calibration file";
    if (!config_.calibration_file.empty()) text += " (" + config_.calibration_file + " not used)";
  }

  ai_subdevice_ = ai_subdevice;
  ao_subdevice_ = ao_subdevice;
  ai_aref_ = aref_value(config_.ai.aref);
  ao_aref_ = aref_value(config_.ao.aref);
  zero_code_ = dev.zero.code;
  path_.emplace(path);
  description_ = std::move(text);
  device_ = dev.release();
}

void ComediDriver::activate() {
  if (device_ == nullptr) throw DriverError("comedi: activate() before configure()");
  if (write_zero() < 0) {
    throw DriverError("cannot write 0 V to " + config_.device + " ao subdevice " + std::to_string(ao_subdevice_) +
                      " channel " + std::to_string(config_.ao.channel) + ": " + comedi_error_text());
  }
  active_ = true;
}

int ComediDriver::write_zero() noexcept {
  return comedi_data_write(device_, ao_subdevice_, static_cast<unsigned>(config_.ao.channel),
                           static_cast<unsigned>(config_.ao.range), ao_aref_, zero_code_);
}

Reading ComediDriver::read() noexcept {
  if (device_ == nullptr) return {IoStatus::io_error, 0.0};
  lsampl_t code = 0;
  if (comedi_data_read(device_, ai_subdevice_, static_cast<unsigned>(config_.ai.channel),
                       static_cast<unsigned>(config_.ai.range), ai_aref_, &code) < 0) {
    last_errno_.store(comedi_errno(), std::memory_order_relaxed);
    // No measurement, no control: 0 V now rather than when the loop reacts.
    (void)write_zero();
    return {IoStatus::io_error, 0.0};
  }
  return path_->reading(code);
}

IoStatus ComediDriver::write(double volts) noexcept {
  if (device_ == nullptr || !active_) return IoStatus::io_error;
  const ComediCommand c = path_->command(volts);
  if (comedi_data_write(device_, ao_subdevice_, static_cast<unsigned>(config_.ao.channel),
                        static_cast<unsigned>(config_.ao.range), ao_aref_, c.code) < 0) {
    last_errno_.store(comedi_errno(), std::memory_order_relaxed);
    // The DAC still holds the previous command; a transient failure may let 0 V through.
    (void)write_zero();
    return IoStatus::io_error;
  }
  return c.status;
}

void ComediDriver::deactivate() noexcept {
  active_ = false;
  if (device_ == nullptr) return;
  // Best effort: there is nothing better to do on failure than to leave the rest of the
  // shutdown running.
  (void)write_zero();
}

std::string ComediDriver::description() const { return description_; }

}  // namespace selftune
