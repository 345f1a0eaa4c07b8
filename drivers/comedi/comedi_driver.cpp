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
    return ValidationError{prefix + "aref", prefix + "aref must be ground, common, diff or other"};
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

std::string comedi_error_text() {
  const int err = comedi_errno();
  const char* text = comedi_strerror(err);
  return text != nullptr ? text : std::strerror(err);
}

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

struct CalibrationFree {
  void operator()(comedi_calibration_t* c) const noexcept { comedi_cleanup_calibration(c); }
};
using CalibrationPtr = std::unique_ptr<comedi_calibration_t, CalibrationFree>;

/// What configure() learned about one channel.
struct ChannelInfo {
  unsigned subdevice = 0;
  int flags = 0;
  comedi_range range{};
  lsampl_t maxdata = 0;
};

ChannelInfo look_up_channel(comedi_t* dev, const std::string& device, const ComediChannelConfig& c, int type,
                            const std::string& field, const char* kind) {
  ChannelInfo info;
  const int n_subdevices = comedi_get_n_subdevices(dev);
  int subdevice = c.subdevice;
  if (subdevice < 0) {
    subdevice = comedi_find_subdevice_by_type(dev, type, 0);
    if (subdevice < 0) throw DriverError(device + " has no " + kind + " subdevice (" + field + "subdevice)");
  } else if (subdevice >= n_subdevices) {
    // comedi_get_subdevice_type does not check the index.
    throw DriverError(field + "subdevice " + std::to_string(subdevice) + " must be < " +
                      std::to_string(n_subdevices) + ", the subdevices of " + device);
  } else if (comedi_get_subdevice_type(dev, static_cast<unsigned>(subdevice)) != type) {
    throw DriverError(field + "subdevice " + std::to_string(subdevice) + " of " + device + " is not an " + kind +
                      " subdevice");
  }
  info.subdevice = static_cast<unsigned>(subdevice);
  const std::string where = "subdevice " + std::to_string(subdevice) + " of " + device;

  const int n_channels = comedi_get_n_channels(dev, info.subdevice);
  if (c.channel >= n_channels) {
    throw DriverError(field + "channel " + std::to_string(c.channel) + " must be < " + std::to_string(n_channels) +
                      ", the channels of " + where);
  }
  const auto channel = static_cast<unsigned>(c.channel);
  const int n_ranges = comedi_get_n_ranges(dev, info.subdevice, channel);
  if (c.range >= n_ranges) {
    throw DriverError(field + "range " + std::to_string(c.range) + " must be < " + std::to_string(n_ranges) +
                      ", the ranges of " + where);
  }
  const comedi_range* range = comedi_get_range(dev, info.subdevice, channel, static_cast<unsigned>(c.range));
  if (range == nullptr) throw DriverError("cannot read " + field + "range of " + where + ": " + comedi_error_text());
  if ((range->unit & RF_EXTERNAL) != 0 || (range->unit & 0xff) != UNIT_volt) {
    // External-reference ranges scale with a voltage the driver cannot know.
    throw DriverError(field + "range " + std::to_string(c.range) + " of " + where +
                      " is not a fixed voltage range");
  }
  info.range = *range;
  info.maxdata = comedi_get_maxdata(dev, info.subdevice, channel);
  if (info.maxdata == 0) throw DriverError("cannot read maxdata of " + where + ": " + comedi_error_text());

  info.flags = comedi_get_subdevice_flags(dev, info.subdevice);
  if ((info.flags & aref_flag(c.aref)) == 0) {
    throw DriverError(field + "aref " + to_string(c.aref) + " is not supported by " + where);
  }
  return info;
}

}  // namespace

ComediDriver::ComediDriver(ComediConfig config)
    : config_(std::move(config)), description_("comedi " + config_.device + " (not configured)") {}

ComediDriver::~ComediDriver() {
  deactivate();
  close();
}

void ComediDriver::close() noexcept {
  if (device_ != nullptr) comedi_close(device_);  // also releases the subdevice locks
  device_ = nullptr;
  path_.reset();
  active_ = false;
}

void ComediDriver::configure() {
  if (auto e = config_.validate()) throw DriverError(e->message);
  deactivate();
  close();

  const std::string& dev_name = config_.device;
  comedi_t* dev = comedi_open(dev_name.c_str());
  if (dev == nullptr) {
    const int err = comedi_errno();
    std::string message = "cannot open " + dev_name + ": " + comedi_error_text();
    if (err == ENOTTY) message += " (not a Comedi device)";
    throw DriverError(message);
  }
  // Owns the handle until everything is known, so a throw below closes it.
  std::unique_ptr<comedi_t, int (*)(comedi_t*)> owner(dev, comedi_close);

  const std::string driver_name = or_unknown(comedi_get_driver_name(dev));
  const std::string board_name = or_unknown(comedi_get_board_name(dev));
  const ChannelInfo ai = look_up_channel(dev, dev_name, config_.ai, COMEDI_SUBD_AI, "comedi.ai.", "analog input");
  const ChannelInfo ao = look_up_channel(dev, dev_name, config_.ao, COMEDI_SUBD_AO, "comedi.ao.", "analog output");

  // Calibration: each subdevice separately, since boards mix soft- and hardware-calibrated ones.
  const bool ai_soft_capable = (ai.flags & SDF_SOFT_CALIBRATED) != 0;
  const bool ao_soft_capable = (ao.flags & SDF_SOFT_CALIBRATED) != 0;
  const bool explicit_file = !config_.calibration_file.empty();
  const bool require_soft = config_.calibration == ComediCalibration::soft;
  if (require_soft && !ai_soft_capable) {
    throw DriverError("comedi.calibration soft: subdevice " + std::to_string(ai.subdevice) + " (ai) of " + dev_name +
                      " is not software-calibrated; use auto or none");
  }
  if (require_soft && !ao_soft_capable) {
    throw DriverError("comedi.calibration soft: subdevice " + std::to_string(ao.subdevice) + " (ao) of " + dev_name +
                      " is not software-calibrated; use auto or none");
  }
  // In auto mode a missing default file falls back to the nominal range (and says so); a
  // file the user named, or soft mode, must work.
  const bool strict = require_soft || explicit_file;
  std::string calibration_note;
  std::string file_path;
  CalibrationPtr calibration;
  if (config_.calibration != ComediCalibration::none && (ai_soft_capable || ao_soft_capable)) {
    if (explicit_file) {
      file_path = config_.calibration_file;
    } else if (char* path = comedi_get_default_calibration_path(dev)) {
      file_path = path;
      std::free(path);  // allocated by comedilib with malloc
    }
    std::string problem;
    std::error_code ec;
    if (file_path.empty()) {
      problem = "no default calibration path for " + dev_name;
    } else if (!std::filesystem::exists(file_path, ec)) {
      problem = "calibration file " + file_path + " does not exist (run comedi_soft_calibrate)";
    } else {
      calibration.reset(comedi_parse_calibration_file(file_path.c_str()));
      if (!calibration) {
        problem = "cannot parse calibration file " + file_path;
      } else if (or_unknown(calibration->driver_name) != driver_name ||
                 or_unknown(calibration->board_name) != board_name) {
        // comedi_get_softcal_converter does not check this; another board's polynomials
        // would be silently wrong.
        problem = "calibration file " + file_path + " is for " + or_unknown(calibration->driver_name) + " " +
                  or_unknown(calibration->board_name) + ", not " + driver_name + " " + board_name;
        calibration.reset();
      }
    }
    if (!problem.empty()) {
      if (strict) throw DriverError("comedi.calibration: " + problem);
      calibration_note = "; " + problem;
    }
  }

  const bool use_soft = config_.calibration != ComediCalibration::none;
  auto input = ComediInputConverter::linear(ai.range, ai.maxdata);
  auto output = ComediOutputConverter::linear(ao.range, ao.maxdata);
  // A software-calibrated board read through the nominal range is off by its raw offset and
  // gain errors; the description says so.
  std::string ai_cal = ai_soft_capable && use_soft ? "nominal range, uncalibrated" : "nominal range";
  std::string ao_cal = ao_soft_capable && use_soft ? "nominal range, uncalibrated" : "nominal range";
  auto soft_polynomial = [&](const ChannelInfo& info, const ComediChannelConfig& c,
                             comedi_conversion_direction direction, const char* kind,
                             comedi_polynomial_t& p) -> bool {
    if (comedi_get_softcal_converter(info.subdevice, static_cast<unsigned>(c.channel),
                                     static_cast<unsigned>(c.range), direction, calibration.get(), &p) == 0) {
      return true;
    }
    if (strict) {
      throw DriverError("comedi.calibration: " + file_path + " has no polynomial for " + kind + " subdevice " +
                        std::to_string(info.subdevice) + " channel " + std::to_string(c.channel) + " range " +
                        std::to_string(c.range));
    }
    return false;
  };
  if (calibration && ai_soft_capable) {
    comedi_polynomial_t p{};
    if (soft_polynomial(ai, config_.ai, COMEDI_TO_PHYSICAL, "ai", p)) {
      input = ComediInputConverter::polynomial(p, ai.range, ai.maxdata);
      ai_cal = "soft calibration";
    } else {
      ai_cal += " (not in the calibration file)";
    }
  }
  if (calibration && ao_soft_capable) {
    comedi_polynomial_t p{};
    if (soft_polynomial(ao, config_.ao, COMEDI_FROM_PHYSICAL, "ao", p)) {
      output = ComediOutputConverter::polynomial(p, ao.range, ao.maxdata);
      ao_cal = "soft calibration";
    } else {
      ao_cal += " (not in the calibration file)";
    }
  }
  ComediSignalPath path(config_, input, output);

  // Another process driving the same DAC would fight the loop; EBUSY here means one does.
  for (unsigned subdevice : {ai.subdevice, ao.subdevice}) {
    if (comedi_lock(dev, subdevice) < 0) {
      throw DriverError("cannot open " + dev_name + ": " + comedi_error_text() + " (subdevice " +
                        std::to_string(subdevice) + " is locked or in use by another process)");
    }
  }

  std::string text = "comedi " + dev_name + " (" + driver_name + " " + board_name + "): ai subdevice ";
  text += std::to_string(ai.subdevice) + " channel " + std::to_string(config_.ai.channel) + " range " +
          std::to_string(config_.ai.range) + " " + format_range(ai.range) + " " + to_string(config_.ai.aref) + ", " +
          ai_cal;
  text += "; ao subdevice " + std::to_string(ao.subdevice) + " channel " + std::to_string(config_.ao.channel) +
          " range " + std::to_string(config_.ao.range) + " " + format_range(ao.range) + " " +
          to_string(config_.ao.aref) + ", " + ao_cal + ", clamped to ";
  text += format_range(comedi_range{path.dac_min(), path.dac_max(), UNIT_volt});
  if (calibration) text += "; calibration file " + file_path;
  text += calibration_note;

  ai_subdevice_ = ai.subdevice;
  ao_subdevice_ = ao.subdevice;
  ai_aref_ = aref_value(config_.ai.aref);
  ao_aref_ = aref_value(config_.ao.aref);
  zero_code_ = path.command(0.0).code;
  path_.emplace(path);
  description_ = std::move(text);
  device_ = owner.release();
  // The DAC holds whatever the last process left (a crashed run may have left the motor
  // turning), so the output goes to 0 V now rather than at activate(), which reports failures.
  deactivate();
}

void ComediDriver::activate() {
  if (device_ == nullptr) throw DriverError("comedi: activate() before configure()");
  if (comedi_data_write(device_, ao_subdevice_, static_cast<unsigned>(config_.ao.channel),
                        static_cast<unsigned>(config_.ao.range), ao_aref_, zero_code_) < 0) {
    throw DriverError("cannot write 0 V to " + config_.device + " ao subdevice " + std::to_string(ao_subdevice_) +
                      " channel " + std::to_string(config_.ao.channel) + ": " + comedi_error_text());
  }
  active_ = true;
}

Reading ComediDriver::read() noexcept {
  if (device_ == nullptr) return {IoStatus::io_error, 0.0};
  lsampl_t code = 0;
  if (comedi_data_read(device_, ai_subdevice_, static_cast<unsigned>(config_.ai.channel),
                       static_cast<unsigned>(config_.ai.range), ai_aref_, &code) < 0) {
    return {IoStatus::io_error, 0.0};
  }
  return path_->reading(code);
}

IoStatus ComediDriver::write(double volts) noexcept {
  if (device_ == nullptr || !active_) return IoStatus::io_error;
  const ComediCommand c = path_->command(volts);
  if (comedi_data_write(device_, ao_subdevice_, static_cast<unsigned>(config_.ao.channel),
                        static_cast<unsigned>(config_.ao.range), ao_aref_, c.code) < 0) {
    return IoStatus::io_error;
  }
  return c.status;
}

void ComediDriver::deactivate() noexcept {
  active_ = false;
  if (device_ == nullptr) return;
  // Best effort: there is nothing better to do on failure than to leave the rest of the
  // shutdown running.
  (void)comedi_data_write(device_, ao_subdevice_, static_cast<unsigned>(config_.ao.channel),
                          static_cast<unsigned>(config_.ao.range), ao_aref_, zero_code_);
}

std::string ComediDriver::description() const { return description_; }

}  // namespace selftune
