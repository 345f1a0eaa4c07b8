#include "tests/drivers/fake_comedi.hpp"

#include <sys/stat.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <fstream>
#include <iostream>
#include <optional>
#include <sstream>

namespace fake_comedi {

namespace {

// ni_mio_common.c: ai_gain_628x for the 625x, range_ni_M_625x_ao, range_digital.
const comedi_range kAiRanges[] = {{-10, 10, UNIT_volt}, {-5, 5, UNIT_volt},     {-2, 2, UNIT_volt},
                                  {-1, 1, UNIT_volt},   {-0.5, 0.5, UNIT_volt}, {-0.2, 0.2, UNIT_volt},
                                  {-0.1, 0.1, UNIT_volt}};
const comedi_range kAoRanges[] = {{-10, 10, UNIT_volt}, {-5, 5, UNIT_volt}, {-1, 1, RF_EXTERNAL}};
const comedi_range kDigital[] = {{0, 1, UNIT_volt}};
constexpr double kExternalReference = 10.0;  // V: what the fake's APFI 0 would carry
constexpr double kInternalReference = 5.0;   // V: what AREF_OTHER selects on an M-series AI

struct Subdevice {
  int type;
  int flags;
  unsigned channels;
  lsampl_t maxdata;
  const comedi_range* ranges;
  unsigned n_ranges;
};

// ni_E_init() for a PCI-6251 with an interrupt: NI_AI_SUBDEV ... NI_FREQ_OUT_SUBDEV.
const Subdevice kTable[kSubdevices] = {
    {COMEDI_SUBD_AI,
     SDF_READABLE | SDF_DIFF | SDF_DITHER | SDF_GROUND | SDF_COMMON | SDF_OTHER | SDF_SOFT_CALIBRATED | SDF_CMD_READ,
     16, 0xffff, kAiRanges, 7},
    {COMEDI_SUBD_AO, SDF_WRITABLE | SDF_DEGLITCH | SDF_GROUND | SDF_SOFT_CALIBRATED | SDF_CMD_WRITE, 2, 0xffff,
     kAoRanges, 3},
    {COMEDI_SUBD_DIO, SDF_READABLE | SDF_WRITABLE | SDF_CMD_WRITE, 8, 1, kDigital, 1},
    {COMEDI_SUBD_UNUSED, 0, 0, 0, nullptr, 0},
    {COMEDI_SUBD_UNUSED, 0, 0, 0, nullptr, 0},
    {COMEDI_SUBD_CALIB, SDF_INTERNAL, 1, 0, nullptr, 0},
    {COMEDI_SUBD_MEMORY, SDF_READABLE | SDF_INTERNAL, 1024, 0xff, nullptr, 0},
    {COMEDI_SUBD_DIO, SDF_READABLE | SDF_WRITABLE | SDF_INTERNAL, 16, 1, kDigital, 1},
    {COMEDI_SUBD_UNUSED, 0, 0, 0, nullptr, 0},
    {COMEDI_SUBD_SERIAL, SDF_READABLE | SDF_WRITABLE | SDF_INTERNAL, 1, 0xff, nullptr, 0},
    {COMEDI_SUBD_DIO, SDF_READABLE | SDF_WRITABLE | SDF_INTERNAL, 8, 1, kDigital, 1},
    {COMEDI_SUBD_COUNTER, SDF_READABLE | SDF_WRITABLE | SDF_LSAMPL | SDF_CMD_READ, 3, 0xffffffff, nullptr, 0},
    {COMEDI_SUBD_COUNTER, SDF_READABLE | SDF_WRITABLE | SDF_LSAMPL | SDF_CMD_READ, 3, 0xffffffff, nullptr, 0},
    {COMEDI_SUBD_COUNTER, SDF_READABLE | SDF_WRITABLE, 1, 0xf, nullptr, 0},
};

struct Handle {
  int magic = 0x6251;
};

/// Everything the fake remembers between calls.
struct State {
  Board board;
  std::optional<selftune::SimMotor> plant;
  bool plant_started = false;
  long steps = 0;
  double dac_v[2] = {0.0, 0.0};
  int open = 0;
  bool locked[kSubdevices] = {};
  long reads = 0;
  long writes = 0;
  int error = 0;  // comedi_errno()
  std::vector<Event> ring = std::vector<Event>(kEventCapacity);
  std::uint64_t next_seq = 0;
  std::string log_path;
};

Handle g_handle;
comedi_t* handle() { return reinterpret_cast<comedi_t*>(&g_handle); }

State& state();

std::int64_t now_ns() noexcept {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1000000000 + ts.tv_nsec;
}

void record(EventKind kind, unsigned subdevice, unsigned channel, unsigned range, unsigned aref, lsampl_t code,
            int error) noexcept {
  State& s = state();
  Event& e = s.ring[s.next_seq % kEventCapacity];
  e.seq = s.next_seq++;
  e.kind = kind;
  e.t_s = static_cast<double>(s.steps) * s.board.period_s;
  e.wall_ns = now_ns();
  e.subdevice = subdevice;
  e.channel = channel;
  e.range = range;
  e.aref = aref;
  e.code = code;
  e.error = error;
}

int fail(int error) noexcept {
  state().error = error;
  return -1;
}

bool valid(comedi_t* dev) noexcept { return dev == handle() && state().open > 0; }

bool valid_subdevice(comedi_t* dev, unsigned subdevice) noexcept { return valid(dev) && subdevice < kSubdevices; }

bool valid_channel(comedi_t* dev, unsigned subdevice, unsigned channel) noexcept {
  return valid_subdevice(dev, subdevice) && channel < kTable[subdevice].channels;
}

/// Whether call number `n` (from 0) fails: from `after` on, `count` times (0: for ever).
bool injected(int error, long after, long count, long n) noexcept {
  return error != 0 && n >= after && (count == 0 || n < after + count);
}

double half_span(const comedi_range& r) noexcept { return 0.5 * (r.max - r.min); }
double lsb(const comedi_range& r, lsampl_t maxdata) noexcept { return (r.max - r.min) / static_cast<double>(maxdata); }

/// V at the AO pin for a code: the raw DAC, with its offset and gain error.
double dac_output(const Board& b, unsigned range, lsampl_t code) noexcept {
  const comedi_range& r = kAoRanges[range];
  const double nominal = r.min + static_cast<double>(code) * lsb(r, 0xffff);
  if ((r.unit & RF_EXTERNAL) != 0) return nominal * kExternalReference;
  return b.ao_gain * nominal + b.ao_offset * half_span(r);
}

/// The raw ADC: the code whose nominal volts, with the board's errors, are `volts`.
lsampl_t adc_code(const Board& b, unsigned range, double volts) noexcept {
  const comedi_range& r = kAiRanges[range];
  const double nominal = (volts - b.ai_offset * half_span(r)) / b.ai_gain;
  const double code = std::nearbyint((nominal - r.min) / lsb(r, 0xffff));
  if (!(code > 0.0)) return 0;
  return code >= 65535.0 ? 65535 : static_cast<lsampl_t>(code);
}

double motor_volts_now(const State& s) noexcept {
  if (s.board.amplifier_disconnected || s.board.amplifier_channel > 1) return 0.0;
  return s.board.amplifier_gain * s.dac_v[s.board.amplifier_channel];
}

double sensor_volts_now(State& s) noexcept {
  if (s.board.dead_sensor) return s.board.dead_sensor_volts;
  const double gain = s.board.reversed_sensor ? -s.board.sensor_gain : s.board.sensor_gain;
  return gain * s.plant->read() + s.board.sensor_offset;
}

/// Volts at an AI channel now; a read of the sensor channel first advances the plant.
double input_volts(State& s, unsigned channel, unsigned aref) noexcept {
  if (aref == AREF_OTHER) return kInternalReference;
  if (channel == s.board.sensor_channel) {
    if (s.plant_started) {
      // Static friction as a dead zone: below break-away the motor does not turn.
      const double v = motor_volts_now(s);
      const double breakaway = s.board.breakaway_volts;
      s.plant->write(std::abs(v) <= breakaway ? 0.0 : v - std::copysign(breakaway, v));
      ++s.steps;
    }
    s.plant_started = true;
    return sensor_volts_now(s);
  }
  if (channel == s.board.loopback_ai_channel && s.board.loopback_ao_channel <= 1) {
    return s.dac_v[s.board.loopback_ao_channel];
  }
  return 0.0;
}

std::optional<int> errno_from(const std::string& text) {
  static const std::pair<const char*, int> kNames[] = {
      {"EIO", EIO},       {"ETIME", ETIME},   {"EACCES", EACCES}, {"EBUSY", EBUSY}, {"ENOENT", ENOENT},
      {"ENOTTY", ENOTTY}, {"ENODEV", ENODEV}, {"EPERM", EPERM},   {"EINVAL", EINVAL}, {"EAGAIN", EAGAIN},
      {"EINTR", EINTR},   {"EFAULT", EFAULT}};
  for (const auto& [name, value] : kNames) {
    if (text == name) return value;
  }
  char* end = nullptr;
  const long value = std::strtol(text.c_str(), &end, 10);
  if (!text.empty() && *end == '\0' && value > 0 && value < 4096) return static_cast<int>(value);
  return std::nullopt;
}

std::optional<double> number_from(const std::string& text) {
  char* end = nullptr;
  const double value = std::strtod(text.c_str(), &end);
  if (text.empty() || *end != '\0' || !std::isfinite(value)) return std::nullopt;
  return value;
}

std::optional<bool> flag_from(const std::string& text) {
  if (text == "1" || text == "true" || text == "yes") return true;
  if (text == "0" || text == "false" || text == "no") return false;
  return std::nullopt;
}

void write_log(const std::string& path) {
  std::ofstream out(path);
  out << "seq,kind,t_s,wall_ns,subdevice,channel,range,aref,code,error\n";
  for (const Event& e : events()) {
    out << e.seq << ',' << to_string(e.kind) << ',' << e.t_s << ',' << e.wall_ns << ',' << e.subdevice << ','
        << e.channel << ',' << e.range << ',' << e.aref << ',' << e.code << ',' << e.error << '\n';
  }
}

void at_exit() {
  const State& s = state();
  if (!s.log_path.empty()) write_log(s.log_path);
}

State& state() {
  static State* s = [] {
    auto* fresh = new State;  // never destroyed: the log is written at exit, after statics go
    fresh->plant.emplace(fresh->board.plant, fresh->board.period_s);
    return fresh;
  }();
  return *s;
}

bool g_environment_applied = false;

void apply_environment() {
  g_environment_applied = true;
  state().board = Board::bench();
  rebuild_plant();
  const char* spec = std::getenv("SELFTUNE_FAKE_COMEDI");
  if (spec == nullptr) return;
  const std::string error = apply(spec);
  if (!error.empty()) {
    std::cerr << "SELFTUNE_FAKE_COMEDI: " << error << "\n";
    std::exit(2);
  }
  rebuild_plant();
  State& s = state();
  if (!s.log_path.empty()) std::atexit(at_exit);
}

}  // namespace

const char* to_string(EventKind kind) {
  switch (kind) {
    case EventKind::open: return "open";
    case EventKind::close: return "close";
    case EventKind::lock: return "lock";
    case EventKind::read: return "read";
    case EventKind::write: return "write";
  }
  return "?";
}

Board& board() {
  if (!g_environment_applied) apply_environment();
  return state().board;
}

void reset() {
  g_environment_applied = true;  // tests start from the defaults, whatever the environment says
  State& s = state();
  s.board = Board{};
  s.open = 0;
  std::fill(std::begin(s.locked), std::end(s.locked), false);
  s.dac_v[0] = s.dac_v[1] = 0.0;
  s.reads = s.writes = 0;
  s.error = 0;
  s.next_seq = 0;
  s.log_path.clear();
  rebuild_plant();
}

void rebuild_plant() {
  State& s = state();
  s.plant.emplace(s.board.plant, s.board.period_s);
  s.plant_started = false;
  s.steps = 0;
}

std::string apply(const std::string& spec) {
  State& s = state();
  Board& b = s.board;
  bool write_calibration = false;
  bool read_error_given = false;
  bool write_error_given = false;
  std::stringstream items(spec);
  std::string item;
  while (std::getline(items, item, ',')) {
    if (item.empty()) continue;
    const auto eq = item.find('=');
    if (eq == std::string::npos) return "\"" + item + "\" is not key=value";
    const std::string key = item.substr(0, eq);
    const std::string value = item.substr(eq + 1);
    const std::string bad = "bad value \"" + value + "\" for " + key;
    auto set_number = [&](double& field) {
      const auto v = number_from(value);
      if (v) field = *v;
      return v.has_value();
    };
    auto set_flag = [&](bool& field) {
      const auto v = flag_from(value);
      if (v) field = *v;
      return v.has_value();
    };
    auto set_int = [&](auto& field, long lo, long hi) {
      const auto v = number_from(value);
      if (!v || *v != std::floor(*v) || *v < static_cast<double>(lo) || *v > static_cast<double>(hi)) return false;
      field = static_cast<std::remove_reference_t<decltype(field)>>(*v);
      return true;
    };
    auto set_errno = [&](int& field) {
      const auto v = errno_from(value);
      if (v) field = *v;
      return v.has_value();
    };
    bool ok = true;
    if (key == "device") b.device = value;
    else if (key == "driver_name") b.driver_name = value;
    else if (key == "board_name") b.board_name = value;
    else if (key == "calibration_file") b.calibration_path = value;
    else if (key == "log") s.log_path = value;
    else if (key == "soft_calibrated") ok = set_flag(b.soft_calibrated);
    else if (key == "write_calibration") ok = set_flag(write_calibration);
    else if (key == "open_error") ok = set_errno(b.open_error);
    else if (key == "lock_busy") ok = set_int(b.lock_busy, 0, kSubdevices - 1);
    else if (key == "flags_error") ok = set_int(b.flags_error, 0, kSubdevices - 1);
    else if (key == "read_error") ok = set_errno(b.read_error), read_error_given = true;
    else if (key == "read_error_after") ok = set_int(b.read_error_after, 0, 1L << 40);
    else if (key == "read_error_count") ok = set_int(b.read_error_count, 0, 1L << 40);
    else if (key == "write_error") ok = set_errno(b.write_error), write_error_given = true;
    else if (key == "write_error_after") ok = set_int(b.write_error_after, 0, 1L << 40);
    else if (key == "write_error_count") ok = set_int(b.write_error_count, 0, 1L << 40);
    else if (key == "ai_offset") ok = set_number(b.ai_offset);
    else if (key == "ai_gain") ok = set_number(b.ai_gain) && b.ai_gain > 0.0;
    else if (key == "ao_offset") ok = set_number(b.ao_offset);
    else if (key == "ao_gain") ok = set_number(b.ao_gain) && b.ao_gain > 0.0;
    else if (key == "amplifier_gain") ok = set_number(b.amplifier_gain);
    else if (key == "amplifier_limit") ok = set_number(b.plant.voltage_limit) && b.plant.voltage_limit > 0.0;
    else if (key == "amplifier_disconnected") ok = set_flag(b.amplifier_disconnected);
    else if (key == "breakaway_volts") ok = set_number(b.breakaway_volts) && b.breakaway_volts >= 0.0;
    else if (key == "sensor_gain") ok = set_number(b.sensor_gain);
    else if (key == "sensor_offset") ok = set_number(b.sensor_offset);
    else if (key == "reversed_sensor") ok = set_flag(b.reversed_sensor);
    else if (key == "dead_sensor") ok = set_flag(b.dead_sensor);
    else if (key == "dead_sensor_volts") ok = set_number(b.dead_sensor_volts);
    else if (key == "period") ok = set_number(b.period_s) && b.period_s > 0.0 && b.period_s <= 1.0;
    else if (key == "initial_angle") ok = set_number(b.plant.initial_angle);
    else if (key == "noise_std") ok = set_number(b.plant.noise_std) && b.plant.noise_std >= 0.0;
    else if (key == "load_torque") ok = set_number(b.plant.load_torque);
    else return "unknown key " + key;
    if (!ok) return bad;
  }
  if ((b.read_error_after > 0 || b.read_error_count > 0) && !read_error_given) b.read_error = EIO;
  if ((b.write_error_after > 0 || b.write_error_count > 0) && !write_error_given) b.write_error = EIO;
  if (auto e = b.plant.validate("plant.")) return e->message;
  if (write_calibration) write_calibration_file(default_calibration_path(), b);
  return "";
}

std::string default_calibration_path() {
  const Board& b = board();
  if (!b.calibration_path.empty()) return b.calibration_path;
  // comedilib: LOCALSTATEDIR/lib/comedi/calibrations/<driver>_<board>_comedi<minor>, '/' in
  // the board name replaced by '-'.
  std::string name = b.board_name;
  std::replace(name.begin(), name.end(), '/', '-');
  const auto digits = b.device.find_last_not_of("0123456789");
  const std::string minor = digits + 1 < b.device.size() ? b.device.substr(digits + 1) : "0";
  return "/var/lib/comedi/calibrations/" + b.driver_name + "_" + name + "_comedi" + minor;
}

void write_calibration_file(const std::string& path, const Board& b) {
  std::FILE* f = std::fopen(path.c_str(), "w");
  if (f == nullptr) {
    std::cerr << "fake_comedi: cannot write " << path << ": " << std::strerror(errno) << "\n";
    std::exit(2);
  }
  // The layout comedi_soft_calibrate writes (comedi_calibrate/save_cal.c).
  std::fprintf(f, "#calibration file generated by comedi_soft_calibrate\n#fake_comedi\n\n{\n");
  std::fprintf(f, "\tdriver_name => \"%s\",\n\tboard_name => \"%s\",\n\tcalibrations =>\n\t[\n",
               b.driver_name.c_str(), b.board_name.c_str());
  auto polynomial = [&](const char* direction, double origin, double c0, double c1) {
    std::fprintf(f, "\t\t\t%s =>\n\t\t\t{\n\t\t\t\texpansion_origin => %.20e,\n", direction, origin);
    std::fprintf(f, "\t\t\t\tcoefficients => [%.20e,%.20e,],\n\t\t\t},\n", c0, c1);
  };
  auto header = [&](unsigned subdevice, const std::string& channels, unsigned range) {
    std::fprintf(f, "\t\t{\n\t\t\tsubdevice => %u,\n\t\t\tchannels => [%s],\n\t\t\tranges => [%u,],\n", subdevice,
                 channels.c_str(), range);
    std::fprintf(f, "\t\t\tarefs => [],\n\t\t\tcaldacs =>\n\t\t\t[\n\t\t\t],\n");
  };
  // AI: per range, all channels; V = gain x (min + code x lsb) + offset, about midscale as the
  // M-series calibration expands it.
  for (unsigned range = 0; range < 7; ++range) {
    const comedi_range& r = kAiRanges[range];
    const double origin = 0.5 * 65535.0;
    header(kAiSubdevice, "", range);
    polynomial("softcal_to_phys", origin, b.ai_gain * (r.min + origin * lsb(r, 0xffff)) + b.ai_offset * half_span(r),
               b.ai_gain * lsb(r, 0xffff));
    std::fprintf(f, "\t\t},\n");
  }
  // AO: per channel and fixed range; code = ((V - offset) / gain - min) / lsb.
  for (unsigned channel = 0; channel < 2; ++channel) {
    for (unsigned range = 0; range < 2; ++range) {
      const comedi_range& r = kAoRanges[range];
      header(kAoSubdevice, std::to_string(channel) + ",", range);
      polynomial("softcal_from_phys", 0.0, (-b.ao_offset * half_span(r) / b.ao_gain - r.min) / lsb(r, 0xffff),
                 1.0 / (b.ao_gain * lsb(r, 0xffff)));
      std::fprintf(f, "\t\t},\n");
    }
  }
  std::fprintf(f, "\t],\n}\n");
  std::fclose(f);
}

std::vector<Event> events() {
  const State& s = state();
  const std::uint64_t n = std::min<std::uint64_t>(s.next_seq, kEventCapacity);
  std::vector<Event> out;
  out.reserve(n);
  for (std::uint64_t seq = s.next_seq - n; seq < s.next_seq; ++seq) out.push_back(s.ring[seq % kEventCapacity]);
  return out;
}

std::vector<Event> events(EventKind kind) {
  std::vector<Event> all = events();
  std::erase_if(all, [kind](const Event& e) { return e.kind != kind; });
  return all;
}

double angle() { return state().plant->angle(); }
double speed() { return state().plant->speed(); }
double dac_volts(unsigned channel) { return channel < 2 ? state().dac_v[channel] : 0.0; }
double motor_volts() { return motor_volts_now(state()); }
double plant_time() { return static_cast<double>(state().steps) * state().board.period_s; }
long read_count() { return state().reads; }
long write_count() { return state().writes; }
int open_handles() { return state().open; }
bool locked(unsigned subdevice) { return subdevice < kSubdevices && state().locked[subdevice]; }

lsampl_t ai_code(double volts, unsigned range) { return adc_code(board(), range, volts); }

lsampl_t ao_calibrated_code(double volts, unsigned range) {
  const Board& b = board();
  const comedi_range& r = kAoRanges[range];
  return static_cast<lsampl_t>(std::nearbyint(((volts - b.ao_offset * half_span(r)) / b.ao_gain - r.min) /
                                              lsb(r, 0xffff)));
}

}  // namespace fake_comedi

// ---------------------------------------------------------------------------------------------
// The wrapped entry points, with comedilib's signatures and error conventions (-1, NULL or 0,
// and comedi_errno()).

using namespace fake_comedi;

extern "C" {

comedi_t* __wrap_comedi_open(const char* path) {
  State& s = state();
  const Board& b = board();
  if (path == nullptr) return fail(EINVAL), nullptr;
  if (b.device != path) {
    struct stat st {};
    return fail(::stat(path, &st) == 0 ? ENOTTY : ENOENT), nullptr;
  }
  if (b.open_error != 0) return fail(b.open_error), nullptr;
  ++s.open;
  record(EventKind::open, 0, 0, 0, 0, 0, 0);
  return handle();
}

int __wrap_comedi_close(comedi_t* dev) {
  State& s = state();
  if (!valid(dev)) return fail(EBADF);
  if (--s.open == 0) std::fill(std::begin(s.locked), std::end(s.locked), false);
  record(EventKind::close, 0, 0, 0, 0, 0, 0);
  return 0;
}

int __wrap_comedi_errno(void) { return state().error; }

const char* __wrap_comedi_get_driver_name(comedi_t* dev) {
  if (!valid(dev)) return fail(EBADF), nullptr;
  return board().driver_name.c_str();
}

const char* __wrap_comedi_get_board_name(comedi_t* dev) {
  if (!valid(dev)) return fail(EBADF), nullptr;
  return board().board_name.c_str();
}

int __wrap_comedi_get_n_subdevices(comedi_t* dev) {
  if (!valid(dev)) return fail(EBADF);
  return static_cast<int>(kSubdevices);
}

int __wrap_comedi_find_subdevice_by_type(comedi_t* dev, int type, unsigned int start) {
  if (!valid(dev)) return fail(EBADF);
  for (unsigned i = start; i < kSubdevices; ++i) {
    if (kTable[i].type == type) return static_cast<int>(i);
  }
  return -1;  // comedilib leaves comedi_errno as it was
}

int __wrap_comedi_get_subdevice_type(comedi_t* dev, unsigned int subdevice) {
  if (!valid_subdevice(dev, subdevice)) return fail(EINVAL);
  return kTable[subdevice].type;
}

int __wrap_comedi_get_subdevice_flags(comedi_t* dev, unsigned int subdevice) {
  if (!valid_subdevice(dev, subdevice)) return fail(EINVAL);
  const State& s = state();
  if (s.board.flags_error == static_cast<int>(subdevice)) return fail(ENODEV);
  int flags = kTable[subdevice].flags;
  if (!s.board.soft_calibrated) flags &= ~SDF_SOFT_CALIBRATED;
  if (s.locked[subdevice]) flags |= SDF_LOCKED | SDF_LOCK_OWNER;
  if (s.board.lock_busy == static_cast<int>(subdevice)) flags |= SDF_LOCKED;
  return flags;
}

int __wrap_comedi_get_n_channels(comedi_t* dev, unsigned int subdevice) {
  if (!valid_subdevice(dev, subdevice)) return fail(EINVAL);
  return static_cast<int>(kTable[subdevice].channels);
}

int __wrap_comedi_get_n_ranges(comedi_t* dev, unsigned int subdevice, unsigned int channel) {
  if (!valid_channel(dev, subdevice, channel)) return fail(EINVAL);
  return static_cast<int>(kTable[subdevice].n_ranges);
}

comedi_range* __wrap_comedi_get_range(comedi_t* dev, unsigned int subdevice, unsigned int channel,
                                      unsigned int range) {
  if (!valid_channel(dev, subdevice, channel) || range >= kTable[subdevice].n_ranges) return fail(EINVAL), nullptr;
  return const_cast<comedi_range*>(&kTable[subdevice].ranges[range]);  // comedilib's own tables are not const
}

lsampl_t __wrap_comedi_get_maxdata(comedi_t* dev, unsigned int subdevice, unsigned int channel) {
  if (!valid_channel(dev, subdevice, channel)) return fail(EINVAL), 0;
  return kTable[subdevice].maxdata;
}

char* __wrap_comedi_get_default_calibration_path(comedi_t* dev) {
  if (!valid(dev)) return fail(EBADF), nullptr;
  return strdup(default_calibration_path().c_str());  // the caller frees it, as comedilib's
}

int __wrap_comedi_lock(comedi_t* dev, unsigned int subdevice) {
  State& s = state();
  if (!valid_subdevice(dev, subdevice)) return fail(EINVAL);
  const bool busy = s.locked[subdevice] || s.board.lock_busy == static_cast<int>(subdevice);
  record(EventKind::lock, subdevice, 0, 0, 0, 0, busy ? EBUSY : 0);
  if (busy) return fail(EBUSY);
  s.locked[subdevice] = true;
  return 0;
}

int __wrap_comedi_data_read(comedi_t* dev, unsigned int subdevice, unsigned int channel, unsigned int range,
                            unsigned int aref, lsampl_t* data) {
  State& s = state();
  if (!valid_channel(dev, subdevice, channel)) return fail(EINVAL);
  const Board& b = s.board;
  int error = 0;
  if (subdevice != kAiSubdevice || range >= 7 || data == nullptr) error = EINVAL;
  else if (b.lock_busy == static_cast<int>(subdevice)) error = EACCES;
  else if (injected(b.read_error, b.read_error_after, b.read_error_count, s.reads)) error = b.read_error;
  ++s.reads;
  lsampl_t code = 0;
  if (error == 0) {
    code = adc_code(b, range, input_volts(s, channel, aref));
    *data = code;
  }
  record(EventKind::read, subdevice, channel, range, aref, code, error);
  return error == 0 ? 1 : fail(error);
}

int __wrap_comedi_data_write(comedi_t* dev, unsigned int subdevice, unsigned int channel, unsigned int range,
                             unsigned int aref, lsampl_t data) {
  State& s = state();
  if (!valid_channel(dev, subdevice, channel)) return fail(EINVAL);
  const Board& b = s.board;
  int error = 0;
  if (subdevice != kAoSubdevice || range >= 3 || data > 0xffff) error = EINVAL;
  else if (b.lock_busy == static_cast<int>(subdevice)) error = EACCES;
  else if (injected(b.write_error, b.write_error_after, b.write_error_count, s.writes)) error = b.write_error;
  ++s.writes;
  if (error == 0) s.dac_v[channel] = dac_output(b, range, data);
  record(EventKind::write, subdevice, channel, range, aref, data, error);
  return error == 0 ? 1 : fail(error);
}

}  // extern "C"
