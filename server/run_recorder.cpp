#include "server/run_recorder.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <fstream>
#include <sstream>

#include "core/pole_placement.hpp"
#include "server/atomic_file.hpp"
#include "server/iso_time.hpp"
#include "server/status_view.hpp"

namespace selftune {

using nlohmann::json;
namespace fs = std::filesystem;

const char* to_string(RunState state) {
  switch (state) {
    case RunState::pending: return "pending";
    case RunState::recording: return "recording";
    case RunState::done: return "done";
    case RunState::failed: return "failed";
    case RunState::interrupted: return "interrupted";
    case RunState::cancelled: return "cancelled";
  }
  return "?";
}

std::optional<RunState> run_state_from_string(const std::string& text) {
  for (RunState s : {RunState::pending, RunState::recording, RunState::done, RunState::failed, RunState::interrupted,
                     RunState::cancelled}) {
    if (text == to_string(s)) return s;
  }
  return std::nullopt;
}

namespace {

/// The id of "run-<id>.json" or "run-<id>-<kind>.csv", or 0.
int id_of(const std::string& name) {
  if (name.rfind("run-", 0) != 0) return 0;
  std::size_t i = 4, digits = 0;
  long id = 0;
  while (i < name.size() && name[i] >= '0' && name[i] <= '9' && digits < 9) {
    id = id * 10 + (name[i] - '0');
    ++i;
    ++digits;
  }
  if (digits == 0 || i == name.size() || (name[i] != '.' && name[i] != '-')) return 0;
  return static_cast<int>(id);
}

/// The error of a start-command element, named as the client sent it: the run's own keys are
/// "to" and "amplitude", and its `commands` object is "commands".
InputError renamed(const InputError& e, bool has_extra) {
  std::string field = e.field(), message = e.what();
  auto replace_prefix = [&](const std::string& from, const std::string& to) {
    if (field.rfind(from, 0) != 0) return false;
    field = to + field.substr(from.size());
    if (message.rfind(from, 0) == 0) message = to + message.substr(from.size());
    return true;
  };
  const std::string start = has_extra ? "[1]." : "[0].";
  if (has_extra && replace_prefix("[0].", "commands.")) return {field, message};
  if (replace_prefix(start + "setpoint", "to")) return {field, message};
  if (replace_prefix(start + "prbs.amplitude", "amplitude")) return {field, message};
  replace_prefix(start, "");
  return {field, message};
}

/// The error of element [k] of an experiment's commands, named as in the file (`fields[k]`).
InputError renamed_element(const InputError& e, const std::vector<std::string>& fields) {
  std::string field = e.field(), message = e.what();
  const std::size_t close = field.find(']');
  if (field.rfind('[', 0) != 0 || close == std::string::npos) return e;
  const std::size_t k = std::stoul(field.substr(1, close - 1));
  if (k >= fields.size()) return e;
  const bool whole = close + 1 == field.size();  // "[k]": the element itself
  const std::string from = field.substr(0, whole ? close + 1 : close + 2);
  const std::string to = whole ? fields[k].substr(0, fields[k].size() - 1) : fields[k];  // without the '.'
  field = to + field.substr(from.size());
  if (const auto at = message.find(from); at != std::string::npos) message.replace(at, from.size(), to);
  if (whole && message.rfind(to, 0) != 0) message = to + ": " + message;  // "empty command" says which
  return {field, message};
}

/// Why a person's commands since an experiment's own last one end it, or "": a STOP, a mode off
/// (even one undone since: `offs` counts them), or any command while the experiment had the
/// motor off. Only for snapshots made after its own last command.
std::string ended_by_person(const SettingsStore::Snapshot& now, bool own_mode_off, std::uint64_t own_offs) {
  if (now.stopped) return "STOP by " + now.stopped->by;
  if (now.offs > own_offs) return "mode off";
  if (own_mode_off) return "a person's command while the experiment had the motor off";
  return "";
}

/// Wall time in ms since 1970 of a CLOCK_MONOTONIC time (the records' clock).
std::int64_t wall_ms(std::int64_t monotonic_ns) {
  const auto wall = std::chrono::system_clock::now().time_since_epoch();
  const auto mono = std::chrono::steady_clock::now().time_since_epoch();
  return (std::chrono::duration_cast<std::chrono::nanoseconds>(wall - mono).count() + monotonic_ns) / 1'000'000;
}

std::int64_t now_ms() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(std::chrono::system_clock::now().time_since_epoch()).count();
}

json optional_json(const std::optional<std::int64_t>& v) { return v ? json(*v) : json(nullptr); }

json step_json(const StepFigures& f, bool prbs_on) {
  json j = {{"t", f.t},
            {"from", f.from},
            {"to", f.to},
            {"overshoot_pct", f.overshoot_pct},
            {"settling_time", f.settling_time ? json(*f.settling_time) : json(nullptr)},
            {"steady_state_error", f.steady_state_error},
            {"noise", json_number(f.noise)}};
  if (prbs_on) j["prbs_on"] = true;
  return j;
}

/// The step response the pole-placement design promises for the estimate of `s` (a unit step
/// from rest, `samples` long, the controller's zeros included), as the summary's
/// designed_step: {"y": [...]} or {"y": null, "why": ...} when none applies.
template <int N>
json designed_step_of(const Sample& s, const LoopSettings& settings, std::size_t samples) {
  std::array<double, N> a{}, b{};
  for (int k = 0; k < N; ++k) {
    a[k] = s.theta[k];
    b[k] = s.theta[N + k];
  }
  const PolePlacementConfig& pp = settings.pole_placement;
  const auto design = design_pole_placement<N>(a, b, desired_polynomial(pp.zeta, pp.wn, settings.sample_time),
                                               pp.min_rcond, pp.observer_pole);
  if (!design.ok) return {{"y", nullptr}, {"why", "the estimate at the step gives no design"}};
  std::vector<double> y(samples);
  designed_step_response<N>(a, b, design.controller, pp.form, static_cast<int>(samples), y.data());
  json out = json::array();
  for (double v : y) out.push_back(json_number(v));
  return {{"y", std::move(out)}, {"zeta", pp.zeta}, {"wn", pp.wn}, {"form", to_string(pp.form)}};
}

json designed_step_json(const Sample& s, const LoopSettings& settings, std::int64_t samples_wanted) {
  if (s.active != ActiveController::adaptive) {
    return {{"y", nullptr}, {"why", std::string("the ") + to_string(s.active) + " controller ran, not pole placement"}};
  }
  // Enough to compare shapes; a long run's tail is flat.
  const auto samples = static_cast<std::size_t>(std::clamp<std::int64_t>(samples_wanted, 1, 5000));
  return s.order == 3 ? designed_step_of<3>(s, settings, samples) : designed_step_of<2>(s, settings, samples);
}

}  // namespace

struct RunRecorder::Plan {
  std::string kind;
  double duration = 10.0;
  json body = json::array();  ///< the commands that start the run, in order
  bool has_extra = false;     ///< body[0] is the request's own `commands`
  json end = nullptr;
  // An experiment: the field prefix of each element of `body`, and the later events.
  std::vector<std::string> fields;
  std::vector<LiveExperiment::Event> events;
  std::vector<LiveExperiment::Event> first_sample_events;
};

RunRecorder::RunRecorder(fs::path log_dir, double period_s, std::string driver_description, SettingsStore& settings)
    : log_dir_(std::move(log_dir)),
      period_s_(period_s),
      driver_description_(std::move(driver_description)),
      settings_(settings) {
  std::lock_guard lock(mutex_);
  load_previous_locked();
}

RunRecorder::~RunRecorder() { interrupt_active(); }

void RunRecorder::set_listener(StateListener listener) {
  std::lock_guard lock(mutex_);
  listener_ = std::move(listener);
}

void RunRecorder::load_previous_locked() {
  std::error_code ec;
  fs::create_directories(log_dir_, ec);
  if (ec) {
    storage_error_ = "log folder " + log_dir_.string() + ": " + ec.message();
    return;
  }
  std::vector<fs::path> metas;
  std::vector<std::pair<int, fs::path>> logs;
  int max_id = 0;
  for (const auto& entry : fs::directory_iterator(log_dir_, ec)) {
    const std::string name = entry.path().filename().string();
    const int id = id_of(name);
    if (id == 0) continue;
    max_id = std::max(max_id, id);  // every file of a run counts: an id is never reused
    if (entry.path().extension() == ".json" && name == "run-" + std::to_string(id) + ".json") metas.push_back(entry.path());
    if (entry.path().extension() == ".csv") logs.emplace_back(id, entry.path());
  }
  if (ec) storage_error_ = "log folder " + log_dir_.string() + ": " + ec.message();
  next_id_ = max_id + 1;

  for (const auto& path : metas) {
    try {
      std::ifstream in(path);
      const json meta = json::parse(in);
      RunRecord run;
      // The file's name is the authority; a body that disagrees with it is damaged.
      run.id = id_of(path.filename().string());
      if (!meta.at("id").is_number_integer() || meta["id"].get<std::int64_t>() != run.id) continue;
      run.kind = meta.at("kind").get<std::string>();
      run.request = meta.value("request", json::object());
      run.state = run_state_from_string(meta.value("state", "done")).value_or(RunState::done);
      run.failure = meta.value("failure", json(nullptr)).is_string() ? meta["failure"].get<std::string>() : "";
      run.samples_written = std::max<std::int64_t>(0, meta.value("samples", std::int64_t{0}));
      run.samples_wanted = std::max<std::int64_t>(0, meta.value("samples_wanted", std::int64_t{0}));
      run.first_sample = meta.value("first_sample", std::int64_t{-1});
      run.created = meta.value("created", "");
      for (auto [key, field] : {std::pair{"started_at", &run.started_at_ms}, std::pair{"ended_at", &run.ended_at_ms}}) {
        if (meta.contains(key) && meta[key].is_number_integer()) *field = meta[key].get<std::int64_t>();
      }
      run.log_file = meta.value("log_file", "");
      run.summary = meta.value("summary", json::object());
      if (run.active()) {
        // The previous server died during it, or could not record its end (a full disk):
        // report what its log really holds.
        run.state = RunState::interrupted;
        std::error_code time_error;
        const auto log_written = fs::last_write_time(log_dir_ / run.log_file, time_error);
        if (!time_error && run.started_at_ms) {
          // Its end as well as we know it: the last write of its log.
          run.ended_at_ms = std::chrono::duration_cast<std::chrono::milliseconds>(
                                std::chrono::file_clock::to_sys(log_written).time_since_epoch())
                                .count();
        }
        if (run.failure.empty()) {
          run.failure = "the server stopped during the run, or could not record how it ended (its metadata said " +
                        meta.value("state", std::string("recording")) + ")";
        }
        if (run.kind == "experiment") run.summary["ended_by"] = run.failure;
        const std::int64_t rows = run.log_file.empty() ? 0 : count_csv_rows((log_dir_ / run.log_file).string());
        run.samples_written = std::max<std::int64_t>(rows, 0);
        try {
          save_meta_locked(run);
        } catch (const StorageError&) {
          // Read-only folder: listed as interrupted anyway; the file says so on the next write.
        }
      }
      runs_.push_back(run);
    } catch (const std::exception&) {
      // A damaged metadata file is not fatal; its run is listed below from its log.
    }
  }
  // A log with no readable metadata is still a run: list it rather than lose it.
  for (const auto& [id, path] : logs) {
    if (std::any_of(runs_.begin(), runs_.end(), [id](const RunRecord& r) { return r.id == id; })) continue;
    RunRecord run;
    run.id = id;
    const std::string name = path.filename().string();
    const auto dash = name.find('-', 4);
    run.kind = dash == std::string::npos ? "record" : name.substr(dash + 1, name.size() - dash - 5);
    run.state = RunState::interrupted;
    run.failure = "metadata missing or damaged; listed from its log";
    run.log_file = name;
    run.samples_written = std::max<std::int64_t>(count_csv_rows(path.string()), 0);
    runs_.push_back(run);
  }
  std::sort(runs_.begin(), runs_.end(), [](const auto& a, const auto& b) { return a.id < b.id; });
}

json RunRecorder::run_json(const RunRecord& run) const {
  return {{"id", run.id},
          {"kind", run.kind},
          {"request", run.request},
          {"state", to_string(run.state)},
          {"failure", run.failure.empty() ? json(nullptr) : json(run.failure)},
          {"samples", run.samples_written},
          {"samples_wanted", run.samples_wanted},
          {"first_sample", run.first_sample},
          {"created", run.created},
          {"started_at", optional_json(run.started_at_ms)},
          {"ended_at", optional_json(run.ended_at_ms)},
          {"log", "/api/runs/" + std::to_string(run.id) + "/log.csv"},
          {"summary", run.summary}};
}

void RunRecorder::save_meta_locked(const RunRecord& run) const {
  json meta = run_json(run);
  meta["log_file"] = run.log_file;
  meta["start_seq"] = run.start_seq;
  meta["end_command"] = run.end_command;
  write_file_atomically(log_dir_ / ("run-" + std::to_string(run.id) + ".json"), meta.dump(2) + "\n");
}

void RunRecorder::try_save_meta_locked(RunRecord& run) {
  try {
    save_meta_locked(run);
  } catch (const StorageError& e) {
    // The run goes on in memory and in its log; the API reports the folder's state.
    storage_error_ = e.what();
  }
}

RunRecorder::Plan RunRecorder::plan_run(const json& request) const {
  using namespace json_detail;
  require_object(request, "");
  const std::string kinds = "\"step\", \"prbs\", \"record\" or \"experiment\"";
  if (!request.contains("kind")) throw InputError("kind", "kind is missing: " + kinds);
  Plan plan;
  plan.kind = get_string(request["kind"], "kind");
  if (plan.kind != "step" && plan.kind != "prbs" && plan.kind != "record" && plan.kind != "experiment") {
    throw InputError("kind", "kind \"" + plan.kind + "\" must be " + kinds);
  }
  if (plan.kind == "experiment") {
    const json* document = nullptr;
    for (const auto& [key, value] : request.items()) {
      if (key == "experiment") document = &value;
      else if (key != "kind") unknown_key(key);  // the duration and the commands are the file's
    }
    if (document == nullptr) throw InputError("experiment", "experiment is missing: the experiment file's JSON object");
    LiveExperiment live = plan_live_experiment(*document, period_s_, settings_.snapshot().plant.has_value(), "experiment.");
    plan.duration = live.duration;
    plan.body = std::move(live.start);
    plan.fields = std::move(live.start_fields);
    plan.events = std::move(live.events);
    plan.first_sample_events = std::move(live.first_sample_events);
    return plan;
  }
  plan.duration = plan.kind == "prbs" ? 20.0 : 10.0;
  json start = json::object(), extra;
  std::optional<double> to, amplitude;
  for (const auto& [key, value] : request.items()) {
    if (key == "kind") continue;
    if (key == "duration") plan.duration = get_number(value, key);
    else if (key == "to" && plan.kind == "step") to = get_number(value, key);
    else if (key == "amplitude" && plan.kind == "prbs") amplitude = get_number(value, key);
    else if (key == "commands") extra = value;
    else unknown_key(key);
  }
  if (plan.kind == "step") {
    if (!to) throw InputError("to", "to is missing: the step's target setpoint, rad");
    start["setpoint"] = *to;
  } else if (plan.kind == "prbs") {
    start["identification"] = true;
    start["prbs"] = {{"enabled", true}};
    if (amplitude) start["prbs"]["amplitude"] = *amplitude;
    plan.end = {{"prbs", {{"enabled", false}}}};
  }  // record: log whatever happens, changing nothing
  if (!(plan.duration > 0 && plan.duration <= 3600)) {
    throw InputError("duration", "duration " + detail::format_value(plan.duration) + " must be in (0, 3600] s");
  }
  if (!extra.is_null()) {
    require_object(extra, "commands");
    plan.body.push_back(extra);  // first, so the run's own keys win
    plan.has_extra = true;
  }
  if (!start.empty()) plan.body.push_back(start);
  return plan;
}

json RunRecorder::start(const json& request) {
  const Plan plan = plan_run(request);
  const bool experiment = plan.kind == "experiment";
  auto rename = [&](const InputError& e) { return experiment ? renamed_element(e, plan.fields) : renamed(e, plan.has_extra); };
  SettingsStore::Parsed preview;
  try {
    if (experiment) {
      // The whole schedule, each event against the settings the ones before it leave, now:
      // a mistake in the last event must not surface minutes into a run on the rig.
      json all = plan.body;
      std::vector<std::string> fields = plan.fields;
      for (const auto& event : plan.events) {
        all.push_back(event.command);
        fields.push_back("experiment.events[" + std::to_string(event.index) + "].");
      }
      try {
        settings_.validate(all, SettingsStore::Scope::run);
      } catch (const InputError& e) {
        throw renamed_element(e, fields);
      }
    }
    preview = settings_.validate(plan.body, SettingsStore::Scope::run);
  } catch (const InputError& e) {
    if (experiment && e.field().rfind("experiment.", 0) == 0) throw;
    throw rename(e);
  }
  const double setpoint_before = settings_.snapshot().settings.setpoint;

  json started;
  int id = 0;
  {
    std::lock_guard lock(mutex_);
    if (const RunRecord* active = active_locked()) {
      throw BusyError("busy: run " + std::to_string(active->id) + " is still " + to_string(active->state));
    }
    RunRecord run;
    run.id = id = next_id_;
    run.kind = plan.kind;
    run.request = request;
    run.created = iso_now();
    run.samples_wanted = static_cast<std::int64_t>(std::llround(plan.duration / period_s_));
    if (experiment) ++run.samples_wanted;  // t = 0 .. duration, as `selftune run` has it
    run.setpoint_before = setpoint_before;
    for (const auto& event : plan.events) run.events.push_back({event, 0, -1});
    run.first_sample_events = plan.first_sample_events;
    run.log_file = "run-" + std::to_string(run.id) + "-" + plan.kind + ".csv";
    run.end_command = plan.end;
    // All or nothing: the log and the metadata exist before the loop is told anything.
    std::vector<std::string> comments = {std::string("selftune ") + SELFTUNE_VERSION + " run " + std::to_string(run.id),
                                         "run: " + request.dump(), "driver: " + driver_description_,
                                         "settings: " + to_json(preview.result.settings).dump()};
    if (preview.result.plant) comments.push_back("plant: " + to_json(*preview.result.plant).dump());
    comments.push_back("units: t s, r y rad, u prbs V, e rad; ident 0 off 1 updating 2 frozen 3 rejected 4 no response");
    const fs::path log_path = log_dir_ / run.log_file;
    std::unique_ptr<CsvLog> log;
    try {
      std::error_code ec;
      fs::create_directories(log_dir_, ec);  // a folder deleted under us is made again
      log = std::make_unique<CsvLog>(log_path.string(), preview.result.settings.estimator.order, comments,
                                     CsvLog::Open::create_new);
      save_meta_locked(run);
    } catch (const StorageError& e) {
      log.reset();
      ::unlink(log_path.c_str());
      storage_error_ = e.what();
      throw;
    }
    storage_error_.clear();
    ++next_id_;
    runs_.push_back(run);
    log_ = std::move(log);
    steps_.reset();
  }

  std::uint64_t seq = 0, offs = 0;
  bool mode_off = false;
  try {
    // An experiment's events would meet a fault in its first sample: refused instead.
    auto not_in_fault = [](const SettingsStore::Snapshot& now, const std::optional<std::string>& fault) {
      if (fault) throw BusyError("the loop is in fault (" + *fault + "): clear it before starting an experiment");
      if (now.stopped) {
        throw BusyError("the loop is stopped (STOP by " + now.stopped->by + "): resume it before starting an experiment");
      }
    };
    const auto submitted =
        settings_.submit(plan.body, SettingsStore::Scope::run, "", experiment ? SettingsStore::Precondition(not_in_fault) : nullptr);
    seq = submitted.seq;
    mode_off = submitted.settings.settings.mode == Mode::off;
    offs = submitted.settings.offs;
  } catch (const std::exception& e) {
    // The settings changed since the check, or the queue is full: undo, keeping the id used.
    // Only its own log: a cancel may have ended it meanwhile and another run begun.
    std::lock_guard lock(mutex_);
    if (const RunRecord* active = active_locked(); active != nullptr && active->id == id) log_.reset();
    ::unlink((log_dir_ / ("run-" + std::to_string(id) + "-" + plan.kind + ".csv")).c_str());
    ::unlink((log_dir_ / ("run-" + std::to_string(id) + ".json")).c_str());
    std::erase_if(runs_, [id](const RunRecord& r) { return r.id == id; });
    if (const auto* input = dynamic_cast<const InputError*>(&e)) throw rename(*input);
    throw;
  }
  {
    std::lock_guard lock(mutex_);
    for (auto& run : runs_) {
      if (run.id == id) {
        run.start_seq = seq;
        run.own_seq = seq;
        run.own_mode_off = mode_off;
        run.own_offs = offs;
        started = run_json(run);
      }
    }
  }
  notify({started});
  return started;
}

RunRecord* RunRecorder::active_locked() {
  for (auto& run : runs_) {
    if (run.active()) return &run;
  }
  return nullptr;
}

void RunRecorder::fail_locked(RunRecord& run, const std::string& reason, const SettingsStore::Snapshot* settings,
                              json& end_command) {
  run.failure = reason;
  end_command = finish_locked(run, RunState::failed, settings);
}

json RunRecorder::finish_locked(RunRecord& run, RunState state, const SettingsStore::Snapshot* settings) {
  run.state = state;
  if (!run.ended_at_ms) run.ended_at_ms = now_ms();
  if (log_) {
    if (log_->close() != 0 && state != RunState::failed) {
      run.state = RunState::failed;
      run.failure = log_->error_text();
    }
    run.samples_written = log_->rows_on_disk();
    log_.reset();
  }
  if (steps_) {
    steps_->finish();
    if (run.kind == "step" && !steps_->steps().empty()) {
      json step = step_json(steps_->steps().back(), prbs_seen_);
      step.erase("t");
      step["prbs_on"] = prbs_seen_;
      run.summary["step"] = std::move(step);
      run.summary["designed_step"] = designed_step_;
    }
    if (run.kind == "experiment") {
      run.summary["steps"] = json::array();
      for (StepFigures f : steps_->steps()) {
        f.t -= static_cast<double>(run.first_sample) * period_s_;  // from the run's start, as in `selftune run`
        run.summary["steps"].push_back(step_json(f, false));
      }
    }
    steps_.reset();
  }
  if (run.kind == "experiment") {
    // When each event was due and when the loop ran with it: late by the publisher's round
    // at fast rates (docs: "Experiments on the rig").
    json events = json::array();
    for (const auto& e : run.first_sample_events) {
      const bool applied = run.first_sample >= 0;
      events.push_back({{"index", e.index},
                        {"t", e.t},
                        {"applied_t", applied ? json(0.0) : json(nullptr)},
                        {"late_samples", applied ? json(0) : json(nullptr)}});
    }
    for (const auto& e : run.events) {
      const std::int64_t due = run.first_sample + e.event.offset;
      const bool applied = e.applied_n >= 0 && run.first_sample >= 0;
      events.push_back({{"index", e.event.index},
                        {"t", e.event.t},
                        {"applied_t", applied ? json(static_cast<double>(e.applied_n - run.first_sample) * period_s_) : json(nullptr)},
                        {"late_samples", applied ? json(e.applied_n - due) : json(nullptr)}});
    }
    run.summary["events"] = std::move(events);
    run.summary["ended_by"] = run.ended_by.empty() ? json(nullptr) : json(run.ended_by);
  }
  if (run.kind == "prbs" && settings != nullptr && settings->plant) {
    run.summary["true_parameters"] = true_parameters(*settings->plant, period_s_, settings->settings.estimator.order);
  }
  try_save_meta_locked(run);
  return run.end_command;
}

void RunRecorder::end_experiment_locked(RunRecord& run, const std::string& why) {
  run.ended_by = why;
  finish_locked(run, RunState::interrupted, nullptr);
}

void RunRecorder::observe(const std::vector<LoopRecord>& records, const SettingsStore::Snapshot& settings) {
  json end_command;
  std::vector<json> changed;
  std::vector<std::size_t> due;  // of an experiment: events to submit now
  int run_id = 0;
  {
    std::lock_guard lock(mutex_);
    RunRecord* active = active_locked();
    if (active == nullptr || active->start_seq == 0 || !log_) return;
    RunRecord& run = *active;
    for (const auto& r : records) {
      if (run.state == RunState::pending) {
        if (r.applied_seq < run.start_seq) continue;
        run.state = RunState::recording;
        run.first_sample = r.sample.n;
        run.started_at_ms = wall_ms(r.monotonic_ns);
        run.first_monotonic_ns = r.monotonic_ns;
        // The step starts from where the motor is, so the figures measure this step alone.
        steps_.emplace(run.kind == "step" ? r.sample.y : run.kind == "experiment" ? run.setpoint_before : r.sample.r,
                       period_s_);
        prbs_seen_ = false;
        designed_step_ = run.kind == "step" ? designed_step_json(r.sample, settings.settings, run.samples_wanted) : json();
        in_fault_ = false;
        try_save_meta_locked(run);
        changed.push_back(run_json(run));
      }
      log_->write(r.sample);
      steps_->observe(r.sample);
      prbs_seen_ = prbs_seen_ || r.sample.prbs != 0.0;
      // Faults are part of the run's record: where they began and why.
      const bool faulted = r.health == LoopHealth::fault;
      if (faulted && !in_fault_) {
        if (!run.summary.contains("faults")) run.summary["faults"] = json::array();
        json fault = fault_json(r);
        fault["t"] = r.sample.t;
        fault["n"] = r.sample.n;
        run.summary["faults"].push_back(std::move(fault));
        try_save_meta_locked(run);
      }
      in_fault_ = faulted;
      if (run.kind == "experiment") {
        for (std::size_t i = 0; i < run.next_event; ++i) {
          ScheduledEvent& e = run.events[i];
          if (e.seq != 0 && e.applied_n < 0 && r.applied_seq >= e.seq) e.applied_n = r.sample.n;
        }
        if (faulted) {
          end_experiment_locked(run, std::string("fault: ") + to_string(r.fault));
          changed.push_back(run_json(run));
          break;
        }
        // Due when the loop is one sample before it: applied at the next sample if the
        // command is there in time, never early.
        while (run.next_event < run.events.size() &&
               r.sample.n + 1 >= run.first_sample + run.events[run.next_event].event.offset) {
          due.push_back(run.next_event++);
        }
      }
      // An experiment's last events may still be on their way at its last sample (late by a
      // publish round at fast rates): it runs on until the loop has them, a final mode off
      // included, for at most a second.
      const bool events_pending =
          run.kind == "experiment" &&
          (run.next_event < run.events.size() || (!run.events.empty() && run.events.back().applied_n < 0)) &&
          run.samples_written + 1 < run.samples_wanted + std::max<std::int64_t>(10, std::llround(1.0 / period_s_));
      if (run.samples_written + 1 >= run.samples_wanted && !events_pending) {
        run.summary["final_sample"] = sample_json(r.sample);
        run.ended_at_ms = wall_ms(r.monotonic_ns);
        end_command = finish_locked(run, RunState::done, &settings);
        changed.push_back(run_json(run));
        break;
      }
      ++run.samples_written;
    }
    if (log_) {
      // At every publish: at most one interval of samples only in memory.
      if (log_->flush() != 0) {
        fail_locked(run, log_->error_text(), &settings, end_command);
        changed.push_back(run_json(run));
      } else {
        run.samples_written = log_->rows_on_disk();
      }
    }
    // A person's STOP or mode off ends an experiment: its next event must not start the motor.
    // Only a command after its own is a person's: the snapshot may predate the experiment's start.
    if (run.active() && run.kind == "experiment" && settings.seq > run.own_seq) {
      const std::string why = ended_by_person(settings, run.own_mode_off, run.own_offs);
      if (!why.empty()) {
        end_experiment_locked(run, why);
        changed.push_back(run_json(run));
      }
    }
    if (!run.active()) due.clear();
    run_id = run.id;
  }
  submit_end(end_command);
  if (!due.empty()) submit_events(run_id, due, changed);
  notify(changed);
}

void RunRecorder::submit_events(int run_id, const std::vector<std::size_t>& due, std::vector<json>& changed) {
  for (const std::size_t i : due) {
    json command;
    bool own_mode_off = false;
    std::uint64_t own_seq = 0, own_offs = 0;
    {
      std::lock_guard lock(mutex_);
      RunRecord* run = active_locked();
      if (run == nullptr || run->id != run_id) return;
      command = run->events[i].event.command;
      own_mode_off = run->own_mode_off;
      own_seq = run->own_seq;
      own_offs = run->own_offs;
    }
    // The checks of observe() again, under the settings' lock: a STOP between the two must win.
    auto still_allowed = [own_mode_off, own_seq, own_offs](const SettingsStore::Snapshot& now,
                                                           const std::optional<std::string>& fault) {
      if (fault) throw BusyError("fault: " + *fault);
      if (now.seq == own_seq) return;  // nothing since its own last command
      if (const std::string why = ended_by_person(now, own_mode_off, own_offs); !why.empty()) throw BusyError(why);
    };
    std::uint64_t seq = 0, offs = 0;
    std::string refused;
    bool mode_off = false;
    try {
      const auto submitted = settings_.submit(command, SettingsStore::Scope::run, "", still_allowed);
      seq = submitted.seq;
      mode_off = submitted.settings.settings.mode == Mode::off;
      offs = submitted.settings.offs;
    } catch (const std::exception& e) {
      refused = e.what();
    }
    std::lock_guard lock(mutex_);
    RunRecord* run = active_locked();
    if (run == nullptr || run->id != run_id) return;
    if (!refused.empty()) {
      const auto& event = run->events[i].event;
      end_experiment_locked(*run, refused + " (events[" + std::to_string(event.index) + "] at t = " +
                                      detail::format_value(event.t) + " s not applied)");
      changed.push_back(run_json(*run));
      return;
    }
    run->events[i].seq = seq;
    run->own_seq = seq;
    run->own_mode_off = mode_off;
    run->own_offs = offs;
  }
}

void RunRecorder::submit_end(const json& end_command) {
  if (end_command.is_null()) return;
  try {
    settings_.submit(end_command, SettingsStore::Scope::run);
  } catch (const std::exception& e) {
    // The end command repeats a validated one; a full queue is the only likely cause.
    std::lock_guard lock(mutex_);
    for (auto it = runs_.rbegin(); it != runs_.rend(); ++it) {
      if (!it->end_command.is_null() && !it->active()) {
        it->summary["end_command_failed"] = e.what();
        try_save_meta_locked(*it);
        break;
      }
    }
  }
}

void RunRecorder::interrupt_active() {
  std::vector<json> changed;
  std::vector<std::pair<Waiter, json>> waiting;
  {
    std::lock_guard lock(mutex_);
    RunRecord* run = active_locked();
    if (run != nullptr) {
      run->failure = "the server was stopped during the run";
      if (run->kind == "experiment") run->ended_by = run->failure;
      finish_locked(*run, RunState::interrupted, nullptr);
      changed.push_back(run_json(*run));
    }
    waiting = take_waiters_locked(Clock::now(), true);  // shutting down: nobody waits on
  }
  answer(waiting);
  notify(changed);
}

void RunRecorder::notify(const std::vector<json>& changed) {
  StateListener listener;
  std::vector<std::pair<Waiter, json>> ended;
  {
    std::lock_guard lock(mutex_);
    listener = listener_;
    if (!changed.empty()) ended = take_waiters_locked(Clock::now(), false);
  }
  answer(ended);
  if (!listener) return;
  for (const auto& run : changed) listener(run);
}

std::vector<std::pair<RunRecorder::Waiter, json>> RunRecorder::take_waiters_locked(Clock::time_point now, bool all) {
  std::vector<std::pair<Waiter, json>> out;
  for (auto it = waiters_.begin(); it != waiters_.end();) {
    const RunRecord* run = nullptr;
    for (const auto& r : runs_) {
      if (r.id == it->id) run = &r;
    }
    if (all || run == nullptr || !run->active() || now >= it->deadline) {
      out.emplace_back(std::move(*it), run != nullptr ? run_json(*run) : json(nullptr));
      it = waiters_.erase(it);
    } else {
      ++it;
    }
  }
  return out;
}

void RunRecorder::answer(std::vector<std::pair<Waiter, json>>& waiters) {
  for (auto& [waiter, run] : waiters) waiter.done(std::move(run));
}

void RunRecorder::when_ended(int id, Clock::duration timeout, std::function<void(json)> done) {
  json now;
  {
    std::lock_guard lock(mutex_);
    // Each wait holds a connection the HTTP layer cannot evict: bounded, so that waits cannot
    // crowd out a STOP.
    if (waiters_.size() >= kMaxWaiters) {
      throw UnavailableError("too many waits on runs (" + std::to_string(kMaxWaiters) + "); poll, or wait less long");
    }
    const RunRecord* run = nullptr;
    for (const auto& r : runs_) {
      if (r.id == id) run = &r;
    }
    if (run == nullptr) throw NotFoundError("no run " + std::to_string(id));
    if (run->active()) {
      waiters_.push_back({id, Clock::now() + timeout, std::move(done)});
      return;
    }
    now = run_json(*run);
  }
  done(std::move(now));
}

void RunRecorder::expire_waiters(Clock::time_point now) {
  std::vector<std::pair<Waiter, json>> expired;
  {
    std::lock_guard lock(mutex_);
    if (waiters_.empty()) return;
    expired = take_waiters_locked(now, false);
  }
  answer(expired);
}

json RunRecorder::cancel(int id) {
  json end_command, cancelled;
  {
    std::lock_guard lock(mutex_);
    RunRecord* run = nullptr;
    for (auto& r : runs_) {
      if (r.id == id) run = &r;
    }
    if (run == nullptr) throw NotFoundError("no run " + std::to_string(id));
    if (!run->active()) {
      throw BusyError("run " + std::to_string(id) + " has ended (" + to_string(run->state) +
                      "): only a pending or recording run can be cancelled");
    }
    end_command = finish_locked(*run, RunState::cancelled, nullptr);
    cancelled = run_json(*run);
  }
  submit_end(end_command);
  notify({cancelled});
  return cancelled;
}

json RunRecorder::list() const {
  std::lock_guard lock(mutex_);
  json out = json::array();
  for (const auto& run : runs_) out.push_back(run_json(run));
  return out;
}

std::optional<std::int64_t> RunRecorder::next_event_due_ns() const {
  std::lock_guard lock(mutex_);
  for (const auto& run : runs_) {
    if (run.state != RunState::recording || run.next_event >= run.events.size()) continue;
    const std::int64_t before = run.events[run.next_event].event.offset - 1;  // the sample before it
    return run.first_monotonic_ns + static_cast<std::int64_t>(std::llround(static_cast<double>(before) * period_s_ * 1e9));
  }
  return std::nullopt;
}

json RunRecorder::page(int limit, int before, bool summaries) const {
  std::lock_guard lock(mutex_);
  json out = json::array();
  int last = 0;
  bool more = false;
  for (auto it = runs_.rbegin(); it != runs_.rend(); ++it) {
    if (before > 0 && it->id >= before) continue;
    if (static_cast<int>(out.size()) == limit) {
      more = true;
      break;
    }
    json run = run_json(*it);
    if (!summaries) run.erase("summary");
    out.push_back(std::move(run));
    last = it->id;
  }
  return {{"runs", std::move(out)}, {"next_before", more ? json(last) : json(nullptr)}};
}

std::optional<json> RunRecorder::get(int id) const {
  std::lock_guard lock(mutex_);
  for (const auto& run : runs_) {
    if (run.id == id) return run_json(run);
  }
  return std::nullopt;
}

std::optional<fs::path> RunRecorder::log_path(int id) const {
  std::lock_guard lock(mutex_);
  for (const auto& run : runs_) {
    if (run.id != id || run.log_file.empty()) continue;
    const fs::path path = log_dir_ / run.log_file;
    std::error_code ec;
    if (fs::is_regular_file(path, ec)) return path;
  }
  return std::nullopt;
}

json RunRecorder::active() const {
  std::lock_guard lock(mutex_);
  for (const auto& run : runs_) {
    if (run.active()) return run_json(run);
  }
  return nullptr;
}

json RunRecorder::storage() const {
  std::lock_guard lock(mutex_);
  return {{"ok", storage_error_.empty()},
          {"error", storage_error_.empty() ? json(nullptr) : json(storage_error_)},
          {"log_dir", log_dir_.string()}};
}

}  // namespace selftune
