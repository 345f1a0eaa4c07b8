#include "server/settings_store.hpp"

#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <memory>

#include "server/iso_time.hpp"

namespace selftune {

using nlohmann::json;
using namespace json_detail;

namespace {

/// The server's own keys of one command object, taken out before the loop's parser sees the
/// rest: stop, resume, clear_fault, commission, and with the simulator {"inject": {...}}.
void take_actions(json& element, SettingsStore::Parsed& out, bool simulator, const std::string& prefix) {
  RtCommand& rt = out.rt;
  for (const char* key : {"stop", "resume"}) {
    if (!element.contains(key)) continue;
    if (!get_bool(element[key], prefix + key)) throw InputError(prefix + key, prefix + key + " can only be true");
    (std::string(key) == "stop" ? out.stop : out.resume) = true;
    element.erase(key);
  }
  if (out.stop && out.resume) throw InputError(prefix + "resume", "stop and resume in one command contradict each other");
  if (out.stop) element["mode"] = "off";
  if (element.contains("clear_fault")) {
    if (get_bool(element["clear_fault"], prefix + "clear_fault")) rt.clear_fault = true;
    element.erase("clear_fault");
  }
  if (element.contains("commission")) {
    rt.commissioning = parse_commissioning(element["commission"], prefix + "commission.");
    rt.start_commissioning = true;
    element.erase("commission");
  }
  if (!element.contains("inject")) return;
  const std::string f = prefix + "inject";
  if (!simulator) throw InputError(f, f + " is available only with the simulator driver");
  const json& inject = element["inject"];
  require_object(inject, f);
  for (const auto& [key, value] : inject.items()) {
    if (key == "sensor") {
      const std::string text = get_string(value, f + ".sensor");
      const auto fault = sensor_fault_from_string(text);
      if (!fault) {
        throw InputError(f + ".sensor", f + ".sensor \"" + text + "\" must be none, read_error, nan, stuck or out_of_range");
      }
      rt.has_sensor_fault = true;
      rt.sensor_fault = *fault;
    } else if (key == "stall") {
      const double stall = get_number(value, f + ".stall");
      if (!(stall > 0 && stall <= 10)) throw InputError(f + ".stall", f + ".stall must be in (0, 10] s");
      rt.stall_ns = static_cast<std::int64_t>(std::llround(stall * 1e9));
    } else {
      unknown_key(f + "." + key);
    }
  }
  element.erase("inject");
}

bool is_only_mode_off(const json& body) {
  const json* one = &body;
  if (body.is_array()) {
    if (body.size() != 1) return false;
    one = &body[0];
  }
  if (!one->is_object() || one->size() != 1) return false;
  return ((*one).contains("mode") && (*one)["mode"] == "off") || ((*one).contains("stop") && (*one)["stop"] == true);
}

}  // namespace

SettingsStore::SettingsStore(const LoopSettings& settings, std::optional<SimPlantSettings> plant, RealtimeLoop& loop,
                             bool require_commissioning)
    : loop_(loop),
      require_commissioning_(require_commissioning),
      rig_limits_(settings),
      current_{settings, std::move(plant), std::nullopt} {}

SettingsStore::Parsed SettingsStore::parse_locked(const json& body, Scope scope, const std::string& prefix) const {
  check_depth(body);
  Parsed out;
  out.result = current_;
  out.only_mode_off = is_only_mode_off(body);
  // A run's own mode off (an experiment's event) keeps its sample: woken early, the loop
  // would apply it up to a period before its time.
  out.wake = out.only_mode_off && scope != Scope::run;
  const bool simulator = current_.plant.has_value();
  if (scope == Scope::config) {
    require_object(body, prefix);
    for (const char* key : {"reset_estimator", "clear_fault", "inject"}) {
      if (body.contains(key)) throw InputError(key, std::string(key) + " is a command: POST it to /api/commands");
    }
  }
  if (!body.is_object() && !body.is_array()) require_object(body, prefix);
  if (body.is_array() && body.empty() && scope != Scope::run) throw InputError(prefix, "empty command list");

  // Each element is parsed on its own, against the settings the elements before it produced,
  // so an error names the element as sent ("[1].setpoint"), whatever its neighbours hold.
  const std::size_t count = body.is_array() ? body.size() : 1;  // an empty run body marks a start only
  for (std::size_t i = 0; i < count; ++i) {
    const std::string element_prefix = body.is_array() ? prefix + "[" + std::to_string(i) + "]." : prefix;
    json element = body.is_array() ? body[i] : body;
    require_object(element, element_prefix.empty() ? "" : element_prefix.substr(0, element_prefix.size() - 1));
    const bool had_keys = !element.empty();
    if (scope == Scope::command) take_actions(element, out, simulator, element_prefix);
    if (had_keys && element.empty()) continue;  // actions only
    const ParsedCommand parsed = parse_command(element, out.result.settings,
                                               out.result.plant ? &*out.result.plant : nullptr, SettingsScope::live,
                                               element_prefix);
    out.result.settings = parsed.loop.settings;
    // Each element, not only the result: a run's commands (an experiment's events) are sent
    // one at a time, and one that loosens a limit and a later one that tightens it again must
    // not pass here and be refused minutes into a run.
    if (require_commissioning_) check_rig_limits(out.result.settings, element_prefix);
    if (scope == Scope::run && out.result.settings.mode != Mode::off) check_mode_allowed(out.result.settings.mode, element_prefix);
    out.rt.loop.reset_estimator = out.rt.loop.reset_estimator || parsed.loop.reset_estimator;
    if (parsed.plant) {
      out.result.plant = parsed.plant;
      out.rt.has_plant = true;
      out.rt.plant = *parsed.plant;
    }
  }
  out.rt.loop.settings = out.result.settings;
  const Mode mode = out.result.settings.mode;
  if (out.resume && fault_ && !out.rt.clear_fault) {
    throw BusyError("resume refused: the loop is in fault (" + *fault_ +
                    "); clear it in the same command, [{\"clear_fault\": true}, {\"resume\": true}], or first");
  }
  const bool latched = (current_.stopped && !out.resume) || out.stop;
  if (latched && (mode != Mode::off || out.rt.start_commissioning)) {
    const std::string by = current_.stopped ? current_.stopped->by + " at " + current_.stopped->at : "this command";
    throw BusyError(std::string(out.rt.start_commissioning ? "commission" : "mode ") +
                    (out.rt.start_commissioning ? "" : to_string(mode)) + " refused: the loop is stopped (STOP by " + by +
                    "); send {\"resume\": true} first, then choose a mode");
  }
  if (out.rt.start_commissioning && mode != Mode::off) {
    throw InputError(prefix + "commission", "the commissioning check runs in mode off, not " + std::string(to_string(mode)) +
                                                ": send {\"mode\": \"off\"} with it or before it");
  }
  if (require_commissioning_ && !commissioned_ && mode != Mode::off) {
    throw InputError(prefix + "mode", std::string("mode ") + to_string(mode) +
                                          " is refused until the commissioning check has passed for this rig's "
                                          "configuration: POST {\"commission\": {}} in mode off (docs/comedi.md)");
  }
  return out;
}

void SettingsStore::check_rig_limits(const LoopSettings& s, const std::string& prefix) const {
  // The rig's limits from its config: what a person checked before the first run.
  const SafetyConfig& rig = rig_limits_.safety;
  auto loosened = [&prefix](const std::string& key, double value, const std::string& allowed) {
    const std::string field = prefix + key;
    return InputError(field, field + " " + detail::format_value(value) + " is beyond this rig's limits: " + allowed +
                                 " (its --config). A command may tighten them, not loosen them; change the config "
                                 "and restart to do that");
  };
  const auto v = [](double x) { return detail::format_value(x); };
  if (s.voltage_limit > rig_limits_.voltage_limit) {
    throw loosened("voltage_limit", s.voltage_limit, "at most " + v(rig_limits_.voltage_limit) + " V");
  }
  if (s.safety.position_min < rig.position_min) {
    throw loosened("safety.position_min", s.safety.position_min, "at least " + v(rig.position_min) + " rad");
  }
  if (s.safety.position_max > rig.position_max) {
    throw loosened("safety.position_max", s.safety.position_max, "at most " + v(rig.position_max) + " rad");
  }
  if (!(s.safety.max_rate > 0) || s.safety.max_rate > rig.max_rate) {
    throw loosened("safety.max_rate", s.safety.max_rate, "in (0, " + v(rig.max_rate) + "] rad/s");
  }
  // The runaway and stuck-sensor checks: 0 turns them off, which loosens them most.
  if (rig.runaway_after > 0 && !(s.safety.runaway_after > 0 && s.safety.runaway_after <= rig.runaway_after)) {
    throw loosened("safety.runaway_after", s.safety.runaway_after, "in (0, " + v(rig.runaway_after) + "] s");
  }
  if (rig.stuck_after > 0 && !(s.safety.stuck_after > 0 && s.safety.stuck_after <= rig.stuck_after)) {
    throw loosened("safety.stuck_after", s.safety.stuck_after, "in (0, " + v(rig.stuck_after) + "] s");
  }
  // The commissioning check verified this sign; another one is positive feedback.
  if (s.supervisor.gain_sign != rig_limits_.supervisor.gain_sign) {
    throw loosened("supervisor.gain_sign", s.supervisor.gain_sign, "the commissioned " + v(rig_limits_.supervisor.gain_sign));
  }
}

void SettingsStore::check_mode_allowed(Mode mode, const std::string& prefix) const {
  if (current_.stopped) {
    throw BusyError("mode " + std::string(to_string(mode)) + " refused: the loop is stopped (STOP by " +
                    current_.stopped->by + " at " + current_.stopped->at + "); send {\"resume\": true} first");
  }
  if (require_commissioning_ && !commissioned_) {
    throw InputError(prefix + "mode", prefix + "mode " + to_string(mode) +
                                          " is refused until the commissioning check has passed for this rig's "
                                          "configuration: POST {\"commission\": {}} in mode off (docs/comedi.md)");
  }
}

SettingsStore::Parsed SettingsStore::validate(const json& body, Scope scope, const std::string& prefix) const {
  std::lock_guard lock(mutex_);
  return parse_locked(body, scope, prefix);
}

std::uint64_t SettingsStore::queue_locked(Parsed& parsed) {
  parsed.rt.seq = next_seq_;
  if (!loop_.submit(parsed.rt)) {
    if (!parsed.only_mode_off) throw BusyError("the loop's command queue is full; try again");
    loop_.force_off(parsed.rt.seq);  // STOP is never refused
  }
  ++next_seq_;
  if (parsed.wake) loop_.wake_for_stop();
  const std::optional<Stopped> stopped = current_.stopped;
  const std::uint64_t offs = current_.offs + (parsed.result.settings.mode == Mode::off ? 1 : 0);
  current_ = parsed.result;
  current_.stopped = stopped;
  current_.seq = parsed.rt.seq;
  current_.offs = offs;
  if (parsed.resume) current_.stopped.reset();
  if (parsed.stop && !current_.stopped) current_.stopped = Stopped{"api", iso_now()};
  return parsed.rt.seq;
}

SettingsStore::Submitted SettingsStore::submit(const json& body, Scope scope, const std::string& prefix) {
  return submit(body, scope, prefix, nullptr);
}

SettingsStore::Submitted SettingsStore::submit(const json& body, Scope scope, const std::string& prefix,
                                               const Precondition& precondition) {
  std::lock_guard lock(mutex_);
  if (precondition) precondition(current_, fault_);
  Parsed parsed = parse_locked(body, scope, prefix);
  const std::uint64_t seq = queue_locked(parsed);
  return {seq, current_};
}

SettingsStore::Submitted SettingsStore::stop(const std::string& by) {
  std::lock_guard lock(mutex_);
  Parsed parsed;
  parsed.result = current_;
  parsed.result.settings.mode = Mode::off;
  parsed.rt.loop.settings = parsed.result.settings;
  parsed.only_mode_off = true;
  parsed.wake = true;
  parsed.stop = true;
  const bool was_stopped = current_.stopped.has_value();
  const std::uint64_t seq = queue_locked(parsed);
  if (!was_stopped) current_.stopped = Stopped{by, iso_now()};
  return {seq, current_};
}

void SettingsStore::set_fault(std::optional<std::string> reason) {
  std::lock_guard lock(mutex_);
  fault_ = std::move(reason);
}

void SettingsStore::set_commissioned(bool passed) {
  std::lock_guard lock(mutex_);
  commissioned_ = passed;
}

bool SettingsStore::commissioned() const {
  std::lock_guard lock(mutex_);
  return commissioned_;
}

SettingsStore::Snapshot SettingsStore::snapshot() const {
  std::lock_guard lock(mutex_);
  return current_;
}

std::uint64_t SettingsStore::last_submitted() const {
  std::lock_guard lock(mutex_);
  return next_seq_ - 1;
}

void SettingsStore::when_applied(std::uint64_t seq, Clock::duration timeout, AppliedCallback done) {
  bool now = false, ok = false;
  {
    std::lock_guard lock(mutex_);
    if (applied_seq_ >= seq) {
      now = ok = true;
    } else if (shut_down_) {
      now = true;
    } else {
      waiters_.push_back({seq, Clock::now() + timeout, std::move(done)});
    }
  }
  if (now) done(ok);
}

bool SettingsStore::wait_applied(std::uint64_t seq, Clock::duration timeout) {
  struct Shared {
    std::mutex mutex;
    std::condition_variable cv;
    std::optional<bool> result;
  };
  auto shared = std::make_shared<Shared>();
  when_applied(seq, timeout, [shared](bool applied) {
    {
      std::lock_guard lock(shared->mutex);
      shared->result = applied;
    }
    shared->cv.notify_all();
  });
  std::unique_lock lock(shared->mutex);
  shared->cv.wait(lock, [&] { return shared->result.has_value(); });
  return *shared->result;
}

void SettingsStore::applied(std::uint64_t seq, Clock::time_point now) {
  std::vector<std::pair<AppliedCallback, bool>> finished;
  {
    std::lock_guard lock(mutex_);
    applied_seq_ = std::max(applied_seq_, seq);
    auto keep = std::partition(waiters_.begin(), waiters_.end(), [&](const Waiter& w) {
      return w.seq > applied_seq_ && w.deadline > now;
    });
    for (auto it = keep; it != waiters_.end(); ++it) finished.emplace_back(std::move(it->done), it->seq <= applied_seq_);
    waiters_.erase(keep, waiters_.end());
  }
  for (auto& [done, ok] : finished) done(ok);
}

void SettingsStore::shutdown() {
  std::vector<Waiter> waiting;
  {
    std::lock_guard lock(mutex_);
    shut_down_ = true;
    waiting.swap(waiters_);
  }
  for (auto& w : waiting) w.done(false);
}

}  // namespace selftune
