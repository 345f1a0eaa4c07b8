#pragma once
// The Comedi driver: one analog input (the position sensor) and one analog output (the motor
// amplifier's input) on a Comedi board, for example an NI PCI-6251 wired to a Feedback
// 33-100/33-110 servo (wiring and calibration: docs/comedi.md).
//
// The code-to-volt conversions are separate classes so they can be checked against comedilib
// without a board: ComediInputConverter (ADC code -> V), ComediOutputConverter (V -> DAC code)
// and ComediSignalPath (code -> rad, motor V -> code, with the unit scaling and the clamps).

#include <comedilib.h>

#include <atomic>
#include <optional>
#include <string>

#include "core/validation.hpp"
#include "drivers/driver.hpp"

namespace selftune {

/// Analog reference of a channel (Comedi AREF_*): "ground" is single-ended against the
/// board's analog ground (NI RSE), "common" against a common sense line (NI NRSE), "diff"
/// differential (on NI boards AI n pairs with AI n+8, for n % 16 < 8). "other" is parsed only
/// to be refused by validate(): on NI boards AREF_OTHER selects the internal calibration
/// source, not the input pin, so the loop would read a constant and drive the motor blind.
enum class ComediAref { ground, common, diff, other };

/// Where the code-to-volt conversion comes from.
enum class ComediCalibration {
  automatic,  ///< "auto": the calibration file's polynomials for a software-calibrated subdevice
              ///< (SDF_SOFT_CALIBRATED; a missing or unreadable file is an error), the nominal
              ///< range for a hardware-calibrated one
  soft,       ///< "soft": as auto, and both subdevices must be software-calibrated
  none,       ///< "none": the nominal range, linear, as comedi_to_phys / comedi_from_phys; the
              ///< only way to run a software-calibrated board uncalibrated
};

const char* to_string(ComediAref aref);
const char* to_string(ComediCalibration calibration);
std::optional<ComediAref> comedi_aref_from_string(const std::string& text);
std::optional<ComediCalibration> comedi_calibration_from_string(const std::string& text);

/// One analog channel on the board.
struct ComediChannelConfig {
  int subdevice = -1;  ///< Comedi subdevice index; -1 finds the first of the right type
  int channel = 0;     ///< channel on that subdevice
  int range = 0;       ///< range index (comedi_get_range); 0 is +-10 V on NI M-series
  ComediAref aref = ComediAref::ground;
};

struct ComediConfig {
  std::string device = "/dev/comedi0";
  ComediChannelConfig ai;  ///< the position sensor
  ComediChannelConfig ao;  ///< the motor amplifier's input

  /// Sensor scaling: angle = sensor_gain * volts + sensor_offset. rad/V, nonzero (the sign
  /// sets the direction).
  double sensor_gain = 1.0;
  /// rad: the angle at 0 V on the input.
  double sensor_offset = 0.0;
  /// Motor volts per DAC volt (the amplifier gain): dac_volts = motor_volts / actuator_gain.
  /// Nonzero; negative if the amplifier inverts.
  double actuator_gain = 1.0;
  /// The DAC output is clamped to +-output_limit, V at the DAC, and to the AO range.
  double output_limit = 10.0;

  ComediCalibration calibration = ComediCalibration::automatic;
  /// Calibration file written by comedi_soft_calibrate / comedi_calibrate; empty means
  /// comedilib's default path for the device (comedi_get_default_calibration_path).
  std::string calibration_file;

  /// Checks the values alone; whether the board has the channel and range is checked by
  /// ComediDriver::configure(). Names the field, for example "comedi.ai.channel -1 ...".
  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix = "comedi.") const;
};

/// Converts ADC codes to volts for one input channel, either linearly through the nominal
/// range (the same arithmetic as comedi_to_phys) or through a calibration polynomial (as
/// comedi_to_physical). Real-time safe once built.
class ComediInputConverter {
 public:
  /// The nominal range: V = min + code / maxdata * (max - min). Throws DriverError if
  /// maxdata is 0 or the range is empty.
  static ComediInputConverter linear(const comedi_range& range, lsampl_t maxdata);
  /// A to-physical polynomial from a calibration file; `range` is kept for the description.
  /// Throws DriverError if the polynomial's order is above 3 or maxdata is 0.
  static ComediInputConverter polynomial(const comedi_polynomial_t& to_physical, const comedi_range& range,
                                         lsampl_t maxdata);

  /// Volts for a code, without the out-of-range check. Real-time safe.
  [[nodiscard]] double to_volts(lsampl_t code) const noexcept;
  /// True at the ends of the scale (code 0 or maxdata): the input is saturated and the
  /// true value is anywhere beyond the range, so it must not be used as a number.
  [[nodiscard]] bool out_of_range(lsampl_t code) const noexcept { return code == 0 || code >= maxdata_; }

  [[nodiscard]] bool calibrated() const noexcept { return calibrated_; }
  [[nodiscard]] lsampl_t maxdata() const noexcept { return maxdata_; }
  [[nodiscard]] const comedi_range& range() const noexcept { return range_; }

 private:
  ComediInputConverter() = default;
  bool calibrated_ = false;
  comedi_range range_{};
  comedi_polynomial_t polynomial_{};
  lsampl_t maxdata_ = 0;
};

/// Converts volts to DAC codes for one output channel, linearly through the nominal range
/// (as comedi_from_phys) or through a calibration polynomial (as comedi_from_physical), and
/// clamps the code to [0, maxdata]. Real-time safe once built.
class ComediOutputConverter {
 public:
  /// The nominal range: code = round((V - min) / (max - min) * maxdata). Throws DriverError
  /// if maxdata is 0 or the range is empty.
  static ComediOutputConverter linear(const comedi_range& range, lsampl_t maxdata);
  /// A from-physical polynomial from a calibration file; `range` bounds the volts the
  /// signal path will ask for. Throws DriverError if the order is above 3 or maxdata is 0.
  static ComediOutputConverter polynomial(const comedi_polynomial_t& from_physical, const comedi_range& range,
                                          lsampl_t maxdata);

  /// The code for `volts`, rounded to nearest and clamped to [0, maxdata] (comedilib's
  /// comedi_from_physical does not clamp: a negative result would wrap). NaN gives the code
  /// for 0 V. Real-time safe.
  [[nodiscard]] lsampl_t to_code(double volts) const noexcept;

  [[nodiscard]] bool calibrated() const noexcept { return calibrated_; }
  [[nodiscard]] lsampl_t maxdata() const noexcept { return maxdata_; }
  [[nodiscard]] const comedi_range& range() const noexcept { return range_; }

 private:
  ComediOutputConverter() = default;
  bool calibrated_ = false;
  comedi_range range_{};
  comedi_polynomial_t polynomial_{};
  lsampl_t maxdata_ = 0;
};

/// The result of converting one motor command.
struct ComediCommand {
  IoStatus status = IoStatus::ok;  ///< not_finite if the command was NaN or infinite (0 V is sent)
  double dac_volts = 0.0;          ///< V at the DAC after scaling and clamping
  lsampl_t code = 0;               ///< the DAC code to write
};

/// Everything between a board code and the loop's units: ADC code -> rad with the
/// out-of-range check and the sensor scaling, motor V -> DAC code with the actuator gain and
/// the clamps. Real-time safe once built.
class ComediSignalPath {
 public:
  /// Throws DriverError if the DAC clamp interval [max(range.min, -output_limit),
  /// min(range.max, output_limit)] is empty. Expects a validated config.
  ComediSignalPath(const ComediConfig& config, const ComediInputConverter& input,
                   const ComediOutputConverter& output);

  /// One sensor code to an angle, rad. out_of_range at the ends of the ADC scale,
  /// not_finite if the scaled value is not finite. Real-time safe.
  [[nodiscard]] Reading reading(lsampl_t code) const noexcept;
  /// One motor voltage (V at the motor) to a DAC code. Real-time safe.
  [[nodiscard]] ComediCommand command(double motor_volts) const noexcept;

  /// The DAC voltage interval the output is clamped to, V.
  [[nodiscard]] double dac_min() const noexcept { return dac_min_; }
  [[nodiscard]] double dac_max() const noexcept { return dac_max_; }
  [[nodiscard]] const ComediInputConverter& input() const noexcept { return input_; }
  [[nodiscard]] const ComediOutputConverter& output() const noexcept { return output_; }

 private:
  ComediInputConverter input_;
  ComediOutputConverter output_;
  double sensor_gain_;
  double sensor_offset_;
  double actuator_gain_;
  double dac_min_;
  double dac_max_;
};

/// The Driver on a Comedi board. configure() opens the device, zeroes the output, checks the
/// channels and ranges, loads the calibration and locks both subdevices against other
/// processes; read() and write() are one comedi_data_read / comedi_data_write each, and one
/// more write of the 0 V code when that call fails.
class ComediDriver final : public Driver {
 public:
  explicit ComediDriver(ComediConfig config);
  /// Puts the output at 0 V and closes the device.
  ~ComediDriver() override;

  /// Validates the config and opens the device; then, in this order: locks the AO subdevice
  /// and writes the nominal 0 V code (from the range alone: the DAC holds whatever the last
  /// process left), checks the AI channel, loads the calibration, writes the calibrated 0 V
  /// code, locks the AI subdevice. Every failure after comedi_open writes the 0 V code known
  /// so far (best effort) before closing, and throws DriverError with comedilib's reason:
  /// "cannot open /dev/comedi0: No such file or directory", a message naming the comedi.*
  /// field when the board lacks what it asks for, the calibration file and what to do when
  /// it is missing. Not real-time; a second call reopens.
  void configure() override;
  /// Writes 0 V and enables write(). Throws DriverError if not configured or the write fails.
  void activate() override;
  /// One sample, rad: io_error if not configured or comedi_data_read fails (then the 0 V code
  /// is written, best effort, and last_errno() says why), out_of_range at the ends of the ADC
  /// scale. Real-time safe: no allocation, no exception.
  Reading read() noexcept override;
  /// Sends `volts` (at the motor) scaled and clamped; io_error if not active or
  /// comedi_data_write fails (then the 0 V code is tried once more and last_errno() says
  /// why), not_finite (and 0 V sent) for NaN. Real-time safe.
  IoStatus write(double volts) noexcept override;
  /// Writes 0 V (errors ignored) and disables write(). Never throws; safe to call twice.
  void deactivate() noexcept override;

  [[nodiscard]] std::string name() const override { return "comedi"; }
  /// One line: device, driver and board name, the subdevice, channel, range and aref of each
  /// side, the DAC clamp, and the calibration file used (or "nominal range, uncalibrated:
  /// calibration none"). Before a successful configure(), "not configured" and the reason.
  [[nodiscard]] std::string description() const override;

  /// comedi_errno() of the last comedi_data_read / comedi_data_write that failed in read() or
  /// write() (ETIME, EIO, EACCES, ENODEV, ...), for the fault report; 0 if none failed since
  /// configure(). A call refused because the driver is not configured or not active makes no
  /// driver call and leaves it unchanged. Real-time safe (an atomic load), any thread.
  [[nodiscard]] int last_errno() const noexcept { return last_errno_.load(std::memory_order_relaxed); }
  [[nodiscard]] int last_error() const noexcept override { return last_errno(); }
  /// comedilib's text for an error number (comedi_strerror: its own codes, else strerror).
  /// Not real-time safe.
  [[nodiscard]] static std::string error_text(int error_number);

  [[nodiscard]] const ComediConfig& config() const noexcept { return config_; }
  /// The conversions in use; empty before configure().
  [[nodiscard]] const std::optional<ComediSignalPath>& signal_path() const noexcept { return path_; }

 private:
  void close() noexcept;
  void configure_device();
  /// The 0 V code to the configured AO channel; the call's result. Real-time safe.
  int write_zero() noexcept;

  ComediConfig config_;
  comedi_t* device_ = nullptr;
  unsigned ai_subdevice_ = 0;
  unsigned ao_subdevice_ = 0;
  unsigned ai_aref_ = AREF_GROUND;
  unsigned ao_aref_ = AREF_GROUND;
  std::optional<ComediSignalPath> path_;
  lsampl_t zero_code_ = 0;  ///< the DAC code for 0 V at the motor
  bool active_ = false;
  std::atomic<int> last_errno_{0};
  std::string description_;
};

}  // namespace selftune
