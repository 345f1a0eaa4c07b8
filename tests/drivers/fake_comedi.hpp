#pragma once
// A fake comedilib for tests and for `selftune-fakeboard`: an NI PCI-6251 wired to a servo rig,
// so that the Comedi driver runs in CI without a board.
//
// Linking. The CMake target selftune_fake_comedi adds `-Wl,--wrap=comedi_X` for the 17 comedilib
// entry points the driver calls, so every call to comedi_X from the objects being linked goes to
// __wrap_comedi_X here:
//   comedi_open, comedi_close, comedi_errno, comedi_get_driver_name, comedi_get_board_name,
//   comedi_get_n_subdevices, comedi_find_subdevice_by_type, comedi_get_subdevice_type,
//   comedi_get_n_channels, comedi_get_n_ranges, comedi_get_range, comedi_get_maxdata,
//   comedi_get_subdevice_flags, comedi_get_default_calibration_path, comedi_lock,
//   comedi_data_read, comedi_data_write.
// Everything else is the real libcomedi, on purpose: comedi_parse_calibration_file and
// comedi_cleanup_calibration (fed a file in comedi_soft_calibrate's format, see
// write_calibration_file), comedi_get_softcal_converter, comedi_to_physical /
// comedi_from_physical, comedi_to_phys / comedi_from_phys and comedi_strerror.
//
// The board: the subdevice table of the kernel's ni_pcimio / ni_mio_common (ni_E_init) for a
// PCI-6251 with an interrupt, 14 subdevices (the flags of those past AO are approximate): 0 AI, 16 channels, 16 bit, ranges +-10, +-5, +-2, +-1, +-0.5, +-0.2, +-0.1 V,
// SDF_READABLE | SDF_DIFF | SDF_DITHER | SDF_GROUND | SDF_COMMON | SDF_OTHER | SDF_SOFT_CALIBRATED |
// SDF_CMD_READ; 1 AO, 2 channels, 16 bit, ranges +-10 V, +-5 V and an external-reference range
// (RF_EXTERNAL, +-1 x the reference), SDF_WRITABLE | SDF_DEGLITCH | SDF_GROUND |
// SDF_SOFT_CALIBRATED | SDF_CMD_WRITE; 2 DIO (8 lines); 3 unused (8255); 4 unused; 5 calibration
// (PWM, internal); 6 EEPROM (1024 bytes); 7 PFI (16 lines); 8 unused (CS5529); 9 serial;
// 10 RTSI (8 lines); 11, 12 counters; 13 frequency output.
// Its raw conversions carry an offset and a gain error (Board::ai_offset ...), which the
// calibration file written by write_calibration_file corrects exactly: a calibrated read of
// the AO loopback gives the volts written, a nominal one does not.
//
// The rig, advanced one sample period per read of the sensor channel (as SimDriver does: the
// first read after reset() samples the initial state, each later one first holds the DAC
// voltage for period_s): the DAC volts of AO `amplifier_channel` times amplifier_gain drive a
// SimMotor (drivers/sim/sim_motor.hpp); AI `sensor_channel` reads sensor_gain x angle +
// sensor_offset; AI `loopback_ai_channel` reads the DAC volts of AO `loopback_ao_channel` (the
// loopback check of docs/comedi.md); every other AI channel reads 0 V, AREF_OTHER the internal
// 5 V reference. Rig faults for the commissioning check: a reversed sensor (the sensor gain
// negated), a dead sensor (the AI reads dead_sensor_volts whatever the angle), a disconnected
// amplifier (the DAC has no effect on the motor).
//
// Every open, close, lock, read and write goes to an event log (the last kEventCapacity).
// Injected faults: a missing device (open_error ENOENT) or one that is not Comedi (ENOTTY),
// EBUSY on lock (lock_busy: another process holds that subdevice, which also makes its reads
// and writes fail with EACCES, as the kernel does), EIO / ETIME / ... on reads and EACCES / ...
// on writes after a number of good ones, -1 from comedi_get_subdevice_flags.
//
// Environment, for a second executable (selftune-fakeboard): SELFTUNE_FAKE_COMEDI holds
// comma-separated key=value pairs (the defaults shown), applied on the first use of board() to
// Board::bench(): the ideal rig of reset() plus what a bench rig has and an ideal one lacks,
// sensor noise (without it a disconnected amplifier looks like a dead sensor) and static
// friction (without it the half-LSB residual of the "0 V" code slowly turns the motor).
//   device=/dev/comedi0       the path comedi_open accepts (others: ENOENT, or ENOTTY if the
//                             file exists)
//   driver_name=ni_pcimio     board_name=pci-6251
//   soft_calibrated=1         0: no SDF_SOFT_CALIBRATED (a hardware-calibrated board)
//   calibration_file=PATH     what comedi_get_default_calibration_path returns (default
//                             /var/lib/comedi/calibrations/<driver>_<board>_comedi<minor>)
//   write_calibration=1       write a matching calibration file there at start-up
//   open_error=ENOENT         comedi_open fails (ENOENT: missing, ENOTTY: not Comedi, EACCES)
//   lock_busy=1               that subdevice is locked by another process
//   flags_error=0             comedi_get_subdevice_flags of that subdevice returns -1 (ENODEV)
//   read_error=ETIME          AI reads fail with this errno ...
//   read_error_after=100      ... after this many good reads (either key alone: EIO, or 0)
//   read_error_count=1        ... this many times, then work again (0: for ever)
//   write_error=EACCES        AO writes fail likewise ...
//   write_error_after=3       ... after this many good writes (configure() writes 2, activate 1)
//   write_error_count=1
//   ai_offset=-0.0025 ai_gain=1.006 ao_offset=0.004 ao_gain=0.992
//                             the board's raw errors: offset as a fraction of half the span
//   amplifier_gain=2.5        motor V per DAC V       amplifier_limit=24   motor V
//   amplifier_disconnected=1  the DAC drives nothing
//   breakaway_volts=0.2       motor V lost to static friction (a dead zone; 0: frictionless)
//   sensor_gain=3             AI V per rad            sensor_offset=0      AI V at 0 rad
//   reversed_sensor=1         dead_sensor=1           dead_sensor_volts=1
//   period=0.05               s of plant time per sensor read: match --period
//   initial_angle=0 noise_std=0.0003 load_torque=0     the SimMotor's (rad, rad, N m)
//   log=PATH                  write the event log as CSV there at exit
// An unknown key or a bad value prints the error and exits with status 2.
//
// Not thread-safe: one caller at a time (the driver's configure() and then its real-time
// thread, as the server runs it). Reads and writes allocate nothing.

#include <comedilib.h>

#include <cstdint>
#include <string>
#include <vector>

#include "drivers/sim/sim_motor.hpp"

namespace fake_comedi {

inline constexpr unsigned kAiSubdevice = 0;
inline constexpr unsigned kAoSubdevice = 1;
inline constexpr unsigned kSubdevices = 14;
inline constexpr std::size_t kEventCapacity = 1 << 16;

enum class EventKind { open, close, lock, read, write };
const char* to_string(EventKind kind);

struct Event {
  std::uint64_t seq = 0;     ///< 0, 1, 2, ... since reset()
  EventKind kind = EventKind::write;
  double t_s = 0.0;          ///< plant time, s: sensor periods advanced x period_s
  std::int64_t wall_ns = 0;  ///< CLOCK_MONOTONIC
  unsigned subdevice = 0;
  unsigned channel = 0;
  unsigned range = 0;
  unsigned aref = 0;
  lsampl_t code = 0;  ///< the code written or read
  int error = 0;      ///< 0, or the errno the call failed with
};

/// Everything a test may set; changes take effect at the next call, except `plant` and
/// `period_s`, which take effect at rebuild_plant() (reset() rebuilds).
struct Board {
  std::string device = "/dev/comedi0";
  std::string driver_name = "ni_pcimio";
  std::string board_name = "pci-6251";
  bool soft_calibrated = true;
  std::string calibration_path;  ///< empty: comedilib's default name for the device

  int open_error = 0;               ///< errno for comedi_open of `device`
  int lock_busy = -1;               ///< subdevice held by another process
  int flags_error = -1;             ///< subdevice whose comedi_get_subdevice_flags fails
  int read_error = 0;               ///< errno for AI reads once read_error_after have passed ...
  long read_error_after = 0;
  long read_error_count = 0;        ///< ... for this many reads (0: all)
  int write_error = 0;              ///< errno for AO writes once write_error_after have passed ...
  long write_error_after = 0;
  long write_error_count = 0;       ///< ... for this many writes (0: all)

  /// Raw conversion errors: V = gain x nominal(code) + offset x (max - min) / 2.
  double ai_offset = -0.0025;
  double ai_gain = 1.006;
  double ao_offset = 0.004;
  double ao_gain = 0.992;

  unsigned amplifier_channel = 0;    ///< AO channel wired to the amplifier
  unsigned sensor_channel = 0;       ///< AI channel wired to the potentiometer
  unsigned loopback_ao_channel = 0;  ///< AO channel looped back ...
  unsigned loopback_ai_channel = 1;  ///< ... to this AI channel
  double amplifier_gain = 2.5;       ///< motor V per DAC V
  bool amplifier_disconnected = false;
  double breakaway_volts = 0.0;  ///< motor V: a dead zone standing for static friction
  double sensor_gain = 3.0;    ///< AI V per rad
  double sensor_offset = 0.0;  ///< AI V at 0 rad
  bool reversed_sensor = false;
  bool dead_sensor = false;
  double dead_sensor_volts = 1.0;

  selftune::SimPlantSettings plant = default_plant();  ///< voltage_limit: the amplifier's rails
  double period_s = 0.05;

  static selftune::SimPlantSettings default_plant() {
    selftune::SimPlantSettings p;
    p.voltage_limit = 24.0;
    return p;
  }
  /// The starting point of SELFTUNE_FAKE_COMEDI: 0.3 mrad of sensor noise, 0.2 V of break-away.
  static Board bench() {
    Board b;
    b.plant.noise_std = 3e-4;
    b.breakaway_volts = 0.2;
    return b;
  }
};

/// The one board. Its first use starts from Board::bench() and applies SELFTUNE_FAKE_COMEDI.
Board& board();
/// Defaults (not the environment), a fresh plant at rest, an empty log, the device closed.
void reset();
/// Applies "key=value,..." (the keys of SELFTUNE_FAKE_COMEDI) to board(); "" or the error.
std::string apply(const std::string& spec);
/// A new plant from board().plant and period_s, at rest, plant time 0.
void rebuild_plant();

/// Writes a calibration file in comedi_soft_calibrate's format whose polynomials undo the
/// raw errors of `b` exactly: AI subdevice 0 to-physical per range, AO subdevice 1
/// from-physical per channel and range, for b.driver_name and b.board_name.
void write_calibration_file(const std::string& path, const Board& b = board());
/// What comedi_get_default_calibration_path returns for board().
std::string default_calibration_path();

/// The log, oldest first (the last kEventCapacity events).
std::vector<Event> events();
/// Only the events of one kind, oldest first.
std::vector<Event> events(EventKind kind);

// Readouts of the emulated hardware.
double angle();                      ///< rad, the plant's true angle
double speed();                      ///< rad/s
double dac_volts(unsigned channel);  ///< V at the AO pin (with the raw errors)
double motor_volts();                ///< V the amplifier applies to the motor
double plant_time();                 ///< s
long read_count();                   ///< AI reads since reset(), failed ones included
long write_count();                  ///< AO writes since reset(), failed ones included
int open_handles();                  ///< comedi_open minus comedi_close
bool locked(unsigned subdevice);     ///< by this process

/// The code the board's ADC gives for `volts` at an input on an AI range, and the code that
/// puts `volts` on an AO pin on an AO range (from the raw errors: references for tests).
lsampl_t ai_code(double volts, unsigned range);
lsampl_t ao_calibrated_code(double volts, unsigned range);

}  // namespace fake_comedi
