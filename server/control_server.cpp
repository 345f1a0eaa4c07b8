#include "server/control_server.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <ctime>
#include <fstream>
#include <sstream>

#include "core/polynomial.hpp"

namespace selftune {

using nlohmann::json;
namespace fs = std::filesystem;

namespace {

std::int64_t clock_ns(clockid_t clock) {
  timespec ts{};
  clock_gettime(clock, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

std::string iso_now() {
  const std::time_t now = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&now, &tm);
  char buffer[32];
  std::strftime(buffer, sizeof buffer, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buffer;
}

json complex_list(const std::vector<std::complex<double>>& zs) {
  json out = json::array();
  for (const auto& z : zs) out.push_back({z.real(), z.imag()});
  return out;
}

/// A finite number for JSON (NaN and infinities are not JSON): null otherwise.
json number(double v) { return std::isfinite(v) ? json(v) : json(nullptr); }

std::string param_name(char part, int k) {
  std::string name(1, part);
  name += std::to_string(k + 1);
  return name;
}

json sample_json(const Sample& s) {
  const int N = s.order;
  json theta = json::object(), controller = json::object();
  for (int k = 0; k < N; ++k) {
    theta[param_name('a', k)] = number(s.theta[k]);
    theta[param_name('b', k)] = number(s.theta[N + k]);
  }
  for (int k = 0; k <= N; ++k) controller["beta" + std::to_string(k)] = number(s.beta[k]);
  controller["alpha"] = number(s.alpha[0]);
  if (N == 3) controller["alpha2"] = number(s.alpha[1]);
  controller["T"] = number(s.T);
  return {{"n", s.n},         {"t", s.t},           {"r", s.r},
          {"y", number(s.y)}, {"u", s.u},           {"u_c", number(s.u_c)},
          {"prbs", s.prbs},   {"e", number(s.e)},   {"estimates", theta},
          {"controller", controller},
          {"p_trace", number(s.p_trace)},
          {"excitation", number(s.excitation)},
          {"rcond", number(s.rcond)}};
}

/// Plant poles and zeros of the estimate, the desired and the actual closed-loop poles.
json poles_json(const Sample& s, const LoopSettings& settings) {
  const int N = s.order;
  std::vector<double> A = {1.0}, B = {0.0}, F = {1.0}, G;
  for (int k = 0; k < N; ++k) {
    A.push_back(s.theta[k]);
    B.push_back(s.theta[N + k]);
  }
  for (int k = 0; k < N - 1; ++k) F.push_back(s.alpha[k]);
  for (int k = 0; k <= N; ++k) G.push_back(s.beta[k]);
  const auto d = desired_polynomial(settings.pole_placement.zeta, settings.pole_placement.wn, settings.sample_time);
  json out;
  bool finite = true;
  for (double v : A) finite = finite && std::isfinite(v);
  for (double v : B) finite = finite && std::isfinite(v);
  out["plant_poles"] = finite ? complex_list(poly_roots_z(A)) : json::array();
  // B = z^-1 (b1 + b2 z^-1 + ..): its zeros are those of b1 + b2 z^-1 + ...
  std::vector<double> b_tail(B.begin() + 1, B.end());
  out["plant_zeros"] = (finite && b_tail[0] != 0.0) ? complex_list(poly_roots_z(b_tail)) : json::array();
  out["desired_poles"] = complex_list(poly_roots_z({1.0, d[0], d[1]}));
  const auto characteristic = poly_add(poly_multiply(poly_multiply(A, {1.0, -1.0}), F), poly_multiply(B, G));
  bool controller_finite = true;
  for (double v : characteristic) controller_finite = controller_finite && std::isfinite(v);
  out["closed_loop_poles"] =
      (finite && controller_finite && s.beta[0] != 0.0) ? complex_list(poly_roots_z(characteristic)) : json::array();
  return out;
}

json true_parameters(const SimPlantSettings& plant, double Ts, int order) {
  const DiscreteModel m = zoh_transfer_function(plant.motor, Ts);
  json out = json::object();
  for (int k = 0; k < order; ++k) {
    out[param_name('a', k)] = m.den[k + 1];
    out[param_name('b', k)] = m.num[k + 1];
  }
  return out;
}

}  // namespace

ControlServer::ControlServer(const ServeOptions& options, const LoopSettings& settings,
                             std::optional<SimPlantSettings> plant, std::unique_ptr<Driver> driver)
    : options_(options),
      driver_(std::move(driver)),
      hub_(options.max_stream_clients, 200),
      settings_(settings),
      plant_(std::move(plant)) {
  fs::create_directories(options_.log_dir);
  load_previous_runs();
  RtOptions rt;
  rt.period_s = options.period_s;
  rt.try_realtime = options.try_realtime;
  rt.cpu = options.rt_cpu;
  rt.max_consecutive_overruns = options.max_overruns;
  rt_ = std::make_unique<RealtimeLoop>(settings, *driver_, dynamic_cast<SimDriver*>(driver_.get()), rt);
}

ControlServer::~ControlServer() { stop(); }

RealtimeStatus ControlServer::start() {
  driver_->configure();
  monotonic_to_wall_ns_ = clock_ns(CLOCK_REALTIME) - clock_ns(CLOCK_MONOTONIC);
  RealtimeStatus status = rt_->start();
  sched_fifo_ = status.sched_fifo;
  memory_locked_ = status.memory_locked;
  rt_cpu_ = status.cpu;
  realtime_warnings_ = status.warnings;
  publishing_ = true;
  publisher_ = std::thread([this] { publisher_main(); });
  return status;
}

void ControlServer::stop() {
  rt_->stop();  // 0 V before anything else
  publishing_ = false;
  applied_.notify_all();  // requests waiting for an acknowledgement return now
  if (publisher_.joinable()) publisher_.join();
  hub_.shutdown();
}

// ---- commands ----

std::uint64_t ControlServer::submit_parsed(const ParsedCommand& command, const ServerActions& actions) {
  RtCommand rt;
  rt.seq = next_seq_;
  rt.loop = command.loop;
  rt.has_plant = command.plant.has_value();
  if (command.plant) rt.plant = *command.plant;
  rt.clear_fault = actions.clear_fault;
  rt.has_sensor_fault = actions.sensor_fault.has_value();
  if (actions.sensor_fault) rt.sensor_fault = *actions.sensor_fault;
  rt.stall_ns = static_cast<std::int64_t>(std::llround(actions.stall_s * 1e9));
  if (!rt_->submit(rt)) throw std::runtime_error("the loop's command queue is full; try again");
  ++next_seq_;
  settings_ = command.loop.settings;
  if (command.plant) plant_ = command.plant;
  return rt.seq;
}

namespace {

/// Takes the server's own action keys out of a command (or each element of an array):
/// clear_fault, and with the simulator the fault injection {"inject": {"sensor", "stall"}}.
template <typename Actions>
json strip_server_actions(const json& body, Actions& actions, bool simulator) {
  using namespace json_detail;
  auto strip_one = [&actions, simulator](json element, const std::string& field) {
    if (!element.is_object()) return element;
    if (element.contains("clear_fault")) {
      if (get_bool(element["clear_fault"], field + "clear_fault")) actions.clear_fault = true;
      element.erase("clear_fault");
    }
    if (element.contains("inject")) {
      const std::string f = field + "inject";
      if (!simulator) throw InputError(f, f + " is available only with the simulator driver");
      const json& inject = element["inject"];
      require_object(inject, f);
      for (const auto& [key, value] : inject.items()) {
        if (key == "sensor") {
          const std::string text = get_string(value, f + ".sensor");
          const auto fault = sensor_fault_from_string(text);
          if (!fault) {
            throw InputError(f + ".sensor", f + ".sensor \"" + text +
                                                "\" must be none, read_error, nan, stuck or out_of_range");
          }
          actions.sensor_fault = *fault;
        } else if (key == "stall") {
          const double stall = get_number(value, f + ".stall");
          if (!(stall > 0 && stall <= 10)) throw InputError(f + ".stall", f + ".stall must be in (0, 10] s");
          actions.stall_s = stall;
        } else {
          unknown_key(f + "." + key);
        }
      }
      element.erase("inject");
    }
    return element;
  };
  if (!body.is_array()) return strip_one(body, "");
  json out = json::array();
  for (std::size_t i = 0; i < body.size(); ++i) {
    json element = strip_one(body[i], std::string("[") + std::to_string(i) + "].");
    if (!(element.is_object() && element.empty() && body[i].is_object() && !body[i].empty())) out.push_back(element);
  }
  return out;
}

}  // namespace

ControlServer::CommandResult ControlServer::submit(const json& body, bool actions) {
  ServerActions server_actions;
  json command = body;
  if (actions) {
    command = strip_server_actions(body, server_actions, plant_.has_value());
  } else if (body.is_object()) {
    for (const char* key : {"reset_estimator", "clear_fault", "inject"}) {
      if (body.contains(key)) throw InputError(key, std::string(key) + " is a command: POST it to /api/commands");
    }
  }
  const bool any_action = server_actions.clear_fault || server_actions.sensor_fault || server_actions.stall_s > 0;
  const bool only_actions =
      any_action && ((command.is_object() && command.empty()) || (command.is_array() && command.empty()));
  std::uint64_t seq = 0;
  CommandResult result;
  {
    std::lock_guard lock(settings_mutex_);
    ParsedCommand parsed;
    if (only_actions) {
      parsed.loop.settings = settings_;
    } else {
      parsed = parse_command(command, settings_, plant_ ? &*plant_ : nullptr, SettingsScope::live);
    }
    seq = submit_parsed(parsed, server_actions);
    result.settings = to_json(settings_);
    if (plant_) result.settings["plant"] = to_json(*plant_);
  }
  result.seq = seq;
  const auto wait = std::chrono::duration<double>(std::max(1.0, 5 * options_.period_s + 2.0 / options_.publish_hz));
  std::unique_lock lock(state_mutex_);
  result.applied = applied_.wait_for(lock, wait, [&] { return applied_seq_ >= seq || !publishing_.load(); }) &&
                   applied_seq_ >= seq;
  return result;
}

// ---- publisher ----

void ControlServer::publisher_main() {
  std::vector<LoopRecord> batch;
  batch.reserve(rt_->records().capacity());
  const auto interval = std::chrono::duration_cast<std::chrono::steady_clock::duration>(
      std::chrono::duration<double>(1.0 / options_.publish_hz));
  auto next = std::chrono::steady_clock::now();
  for (;;) {
    const bool last_round = !publishing_.load();
    LoopRecord record;
    while (rt_->records().pop(record)) batch.push_back(record);
    if (!batch.empty()) {
      publish(batch);
      observe_runs(batch);
      batch.clear();
    }
    if (last_round) break;
    next += interval;
    std::this_thread::sleep_until(next);
  }
  std::lock_guard lock(runs_mutex_);
  for (auto& run : runs_) {
    if (run.state == "recording" || run.state == "pending") finish_run(run, "interrupted");
  }
}

void ControlServer::publish(const std::vector<LoopRecord>& records) {
  {
    std::lock_guard lock(state_mutex_);
    for (const auto& r : records) {
      jitter_.add(r.wake_latency_ns);
      compute_.add(r.compute_ns);
      overruns_total_ += r.missed_deadlines;
      if (r.missed_deadlines > 0) ++late_samples_total_;
    }
    records_total_ += static_cast<std::int64_t>(records.size());
    latest_ = records.back();
    applied_seq_ = records.back().applied_seq;
  }
  applied_.notify_all();

  // One batch event for every client: columns of numbers, so a browser appends them directly.
  const int N = records.front().sample.order;
  json columns;
  std::vector<std::string> names = {"t", "r", "y", "u", "u_c", "prbs", "e", "p_trace", "excitation"};
  std::vector<std::vector<double>> values(names.size());
  json wall = json::array(), ident = json::array();
  std::vector<std::vector<double>> theta(2 * static_cast<std::size_t>(N)), beta(N + 1), alpha(N - 1);
  for (const auto& r : records) {
    const Sample& s = r.sample;
    const double row[] = {s.t, s.r, s.y, s.u, s.u_c, s.prbs, s.e, s.p_trace, s.excitation};
    for (std::size_t i = 0; i < names.size(); ++i) values[i].push_back(row[i]);
    for (int k = 0; k < 2 * N; ++k) theta[k].push_back(s.theta[k]);
    for (int k = 0; k <= N; ++k) beta[k].push_back(s.beta[k]);
    for (int k = 0; k < N - 1; ++k) alpha[k].push_back(s.alpha[k]);
    wall.push_back(static_cast<double>(r.monotonic_ns + monotonic_to_wall_ns_) * 1e-6);
    ident.push_back(static_cast<int>(s.ident));
  }
  auto column = [](const std::vector<double>& v) {
    json out = json::array();
    for (double x : v) out.push_back(number(x));
    return out;
  };
  for (std::size_t i = 0; i < names.size(); ++i) columns[names[i]] = column(values[i]);
  for (int k = 0; k < N; ++k) {
    columns[param_name('a', k)] = column(theta[k]);
    columns[param_name('b', k)] = column(theta[N + k]);
  }
  for (int k = 0; k <= N; ++k) columns["beta" + std::to_string(k)] = column(beta[k]);
  columns["alpha"] = column(alpha[0]);
  if (N == 3) columns["alpha2"] = column(alpha[1]);
  columns["wall_ms"] = wall;
  columns["ident"] = ident;
  const LoopRecord& last = records.back();
  columns["n0"] = records.front().sample.n;
  columns["count"] = records.size();
  columns["mode"] = to_string(last.sample.mode);
  columns["active"] = to_string(last.sample.active);
  columns["health"] = to_string(last.health);
  auto event = std::make_shared<std::string>("event: samples\ndata: " + columns.dump() + "\n\n");
  hub_.broadcast(event);

  // A status event whenever something a user watches changes state.
  std::ostringstream status;
  status << to_string(last.sample.mode) << to_string(last.sample.active) << to_string(last.health)
         << to_string(last.fault) << last.sample.converged << last.sample.estimate_valid
         << static_cast<int>(last.sample.ident) << last.applied_seq;
  if (status.str() != last_status_) {
    last_status_ = status.str();
    hub_.broadcast(std::make_shared<std::string>("event: status\ndata: " + state().dump() + "\n\n"));
  }
}

// ---- runs ----

json ControlServer::run_json(const RunRecord& run) const {
  return {{"id", run.id},
          {"kind", run.kind},
          {"request", run.request},
          {"state", run.state},
          {"samples", run.samples_written},
          {"samples_wanted", run.samples_wanted},
          {"first_sample", run.first_sample},
          {"created", run.created},
          {"log", "/api/runs/" + std::to_string(run.id) + "/log.csv"},
          {"summary", run.summary}};
}

void ControlServer::save_run_meta(const RunRecord& run) {
  json meta = run_json(run);
  meta["log_file"] = run.log_file;
  meta["start_seq"] = run.start_seq;
  meta["end_command"] = run.end_command;
  const fs::path path = fs::path(options_.log_dir) / ("run-" + std::to_string(run.id) + ".json");
  const fs::path tmp = path.string() + ".tmp";
  {
    std::ofstream out(tmp);
    out << meta.dump(2) << "\n";
  }
  fs::rename(tmp, path);  // atomic: a kill leaves the old or the new file, never half of one
}

void ControlServer::load_previous_runs() {
  for (const auto& entry : fs::directory_iterator(options_.log_dir)) {
    const std::string name = entry.path().filename().string();
    if (name.rfind("run-", 0) != 0 || entry.path().extension() != ".json") continue;
    try {
      std::ifstream in(entry.path());
      const json meta = json::parse(in);
      RunRecord run;
      run.id = meta.at("id").get<int>();
      run.kind = meta.at("kind").get<std::string>();
      run.request = meta.value("request", json::object());
      run.state = meta.value("state", "done");
      run.samples_written = meta.value("samples", std::int64_t{0});
      run.samples_wanted = meta.value("samples_wanted", std::int64_t{0});
      run.first_sample = meta.value("first_sample", std::int64_t{-1});
      run.created = meta.value("created", "");
      run.log_file = meta.value("log_file", "");
      run.summary = meta.value("summary", json::object());
      if (run.state == "pending" || run.state == "recording") {
        run.state = "interrupted";  // the previous server died during it
        save_run_meta(run);
      }
      next_run_id_ = std::max(next_run_id_, run.id + 1);
      runs_.push_back(run);
    } catch (const std::exception&) {
      // A damaged metadata file is skipped, not fatal: its CSV log is still there.
    }
  }
  std::sort(runs_.begin(), runs_.end(), [](const auto& a, const auto& b) { return a.id < b.id; });
}

json ControlServer::start_run(const json& request) {
  using namespace json_detail;
  require_object(request, "");
  if (!request.contains("kind")) throw InputError("kind", "kind is missing: \"step\", \"prbs\" or \"record\"");
  const std::string kind = get_string(request["kind"], "kind");
  double duration = kind == "prbs" ? 20.0 : 10.0;
  json start = json::object(), end = nullptr;
  std::optional<double> to, amplitude;
  json extra;
  for (const auto& [key, value] : request.items()) {
    if (key == "kind") continue;
    if (key == "duration") duration = get_number(value, key);
    else if (key == "to" && kind == "step") to = get_number(value, key);
    else if (key == "amplitude" && kind == "prbs") amplitude = get_number(value, key);
    else if (key == "commands") extra = value;
    else unknown_key(key);
  }
  if (kind == "step") {
    if (!to) throw InputError("to", "to is missing: the step's target setpoint, rad");
    start["setpoint"] = *to;
  } else if (kind == "prbs") {
    start["identification"] = true;
    start["prbs"] = {{"enabled", true}};
    if (amplitude) start["prbs"]["amplitude"] = *amplitude;
    end = {{"prbs", {{"enabled", false}}}};
  } else if (kind != "record") {  // record: log whatever happens, changing nothing
    throw InputError("kind", "kind \"" + kind + "\" must be \"step\", \"prbs\" or \"record\"");
  }
  if (!(duration > 0 && duration <= 3600)) {
    throw InputError("duration", "duration " + detail::format_value(duration) + " must be in (0, 3600] s");
  }
  json commands = start.empty() ? json::array() : json::array({start});
  if (!extra.is_null()) {
    require_object(extra, "commands");
    commands.insert(commands.begin(), extra);  // the run's own keys win
  }

  std::lock_guard runs_lock(runs_mutex_);
  for (const auto& run : runs_) {
    if (run.state == "pending" || run.state == "recording") {
      throw std::runtime_error("busy: run " + std::to_string(run.id) + " is still recording");
    }
  }
  RunRecord run;
  run.id = next_run_id_;
  run.kind = kind;
  run.request = request;
  run.created = iso_now();
  run.samples_wanted = static_cast<std::int64_t>(std::llround(duration / options_.period_s));
  run.log_file = "run-" + std::to_string(run.id) + "-" + kind + ".csv";
  run.end_command = end;
  {
    std::lock_guard lock(settings_mutex_);
    ParsedCommand parsed;
    parsed.loop.settings = settings_;  // a record run with no commands marks its start only
    if (!commands.empty()) {
      parsed = parse_command(commands, settings_, plant_ ? &*plant_ : nullptr, SettingsScope::live, "commands");
    }
    run.start_seq = submit_parsed(parsed, ServerActions{});
  }
  ++next_run_id_;
  runs_.push_back(run);
  save_run_meta(run);
  return run_json(run);
}

void ControlServer::observe_runs(const std::vector<LoopRecord>& records) {
  std::lock_guard lock(runs_mutex_);
  auto it = std::find_if(runs_.begin(), runs_.end(),
                         [](const RunRecord& r) { return r.state == "pending" || r.state == "recording"; });
  if (it == runs_.end()) return;
  RunRecord& run = *it;
  for (const auto& r : records) {
    if (run.state == "pending") {
      if (r.applied_seq < run.start_seq) continue;
      run.state = "recording";
      run.first_sample = r.sample.n;
      std::vector<std::string> comments = {std::string("selftune ") + SELFTUNE_VERSION + " run " + std::to_string(run.id),
                                           "run: " + run.request.dump(), "driver: " + driver_->description()};
      {
        std::lock_guard settings_lock(settings_mutex_);
        comments.push_back("settings: " + to_json(settings_).dump());
        if (plant_) comments.push_back("plant: " + to_json(*plant_).dump());
      }
      comments.push_back("units: t s, r y rad, u prbs V, e rad; ident 0 off 1 updating 2 frozen 3 rejected");
      run_log_ = std::make_unique<CsvLog>((fs::path(options_.log_dir) / run.log_file).string(), r.sample.order, comments);
      // The step starts from where the motor is, so the figures measure this step alone.
      run_steps_.emplace(run.kind == "step" ? r.sample.y : r.sample.r, options_.period_s);
      run_in_fault_ = false;
      save_run_meta(run);
    }
    run_log_->write(r.sample);
    run_steps_->observe(r.sample);
    // Faults are part of the run's record: where they began and why.
    const bool faulted = r.health == LoopHealth::fault;
    if (faulted && !run_in_fault_) {
      if (!run.summary.contains("faults")) run.summary["faults"] = json::array();
      run.summary["faults"].push_back({{"t", r.sample.t}, {"n", r.sample.n}, {"reason", to_string(r.fault)},
                                       {"io", to_string(r.io)}});
      save_run_meta(run);
    }
    run_in_fault_ = faulted;
    if (++run.samples_written >= run.samples_wanted) {
      run.summary["final_sample"] = sample_json(r.sample);
      finish_run(run, "done");
      return;
    }
  }
  if (run_log_) run_log_->flush();  // at every publish: at most one interval of samples only in memory
}

void ControlServer::finish_run(RunRecord& run, const std::string& state) {
  run.state = state;
  if (run_log_) {
    run_log_->flush();
    run_log_.reset();
  }
  if (run_steps_) {
    run_steps_->finish();
    if (run.kind == "step" && !run_steps_->steps().empty()) {
      const StepFigures& f = run_steps_->steps().back();
      run.summary["step"] = {{"from", f.from},
                             {"to", f.to},
                             {"overshoot_pct", f.overshoot_pct},
                             {"settling_time", f.settling_time ? json(*f.settling_time) : json(nullptr)},
                             {"steady_state_error", f.steady_state_error}};
    }
    run_steps_.reset();
  }
  if (run.kind == "prbs" && plant_) {
    std::lock_guard lock(settings_mutex_);
    run.summary["true_parameters"] = true_parameters(*plant_, options_.period_s, settings_.estimator.order);
  }
  save_run_meta(run);
  if (!run.end_command.is_null() && publishing_.load()) {
    try {
      std::lock_guard lock(settings_mutex_);
      submit_parsed(parse_command(run.end_command, settings_, plant_ ? &*plant_ : nullptr), ServerActions{});
    } catch (const std::exception&) {
      // The end command repeats a validated one; a full queue is retried by nobody: report it.
      run.summary["end_command_failed"] = true;
      save_run_meta(run);
    }
  }
}

json ControlServer::list_runs() {
  std::lock_guard lock(runs_mutex_);
  json out = json::array();
  for (const auto& run : runs_) out.push_back(run_json(run));
  return out;
}

std::optional<json> ControlServer::run(int id) {
  std::lock_guard lock(runs_mutex_);
  for (const auto& run : runs_) {
    if (run.id == id) return run_json(run);
  }
  return std::nullopt;
}

std::optional<fs::path> ControlServer::run_log(int id) {
  std::lock_guard lock(runs_mutex_);
  for (const auto& run : runs_) {
    if (run.id != id || run.log_file.empty()) continue;
    const fs::path path = fs::path(options_.log_dir) / run.log_file;
    if (fs::exists(path)) return path;
  }
  return std::nullopt;
}

// ---- state ----

json ControlServer::state() {
  LoopSettings settings;
  std::optional<SimPlantSettings> plant;
  {
    std::lock_guard lock(settings_mutex_);
    settings = settings_;
    plant = plant_;
  }
  json active_run = nullptr;
  {
    std::lock_guard lock(runs_mutex_);
    for (const auto& run : runs_) {
      if (run.state == "pending" || run.state == "recording") active_run = run_json(run);
    }
  }
  std::lock_guard lock(state_mutex_);
  json out;
  out["settings"] = to_json(settings);
  out["run"] = active_run;
  out["driver"] = {{"name", driver_->name()}, {"description", driver_->description()}};
  out["loop"] = {{"period_s", options_.period_s},
                 {"samples", records_total_},
                 {"overruns", overruns_total_},
                 {"late_samples", late_samples_total_},
                 {"dropped_records", rt_->dropped_records()},
                 {"jitter_p50_s", jitter_.quantile_s(0.5)},
                 {"jitter_p99_s", jitter_.quantile_s(0.99)},
                 {"jitter_max_s", jitter_.max_s()},
                 {"compute_p50_s", compute_.quantile_s(0.5)},
                 {"compute_max_s", compute_.max_s()},
                 {"sched_fifo", sched_fifo_},
                 {"memory_locked", memory_locked_},
                 {"cpu", rt_cpu_ >= 0 ? json(rt_cpu_) : json(nullptr)},
                 {"running", rt_->running()}};
  out["stream_clients"] = hub_.clients();
  if (plant) out["true_parameters"] = true_parameters(*plant, options_.period_s, settings.estimator.order);
  if (!latest_) {
    out["sample"] = nullptr;
    out["status"] = {{"health", "starting"}};
    return out;
  }
  const LoopRecord& r = *latest_;
  const Sample& s = r.sample;
  out["sample"] = sample_json(s);
  out["sample"]["wall_ms"] = static_cast<double>(r.monotonic_ns + monotonic_to_wall_ns_) * 1e-6;
  out["status"] = {{"mode", to_string(s.mode)},
                   {"active", to_string(s.active)},
                   {"form", to_string(settings.pole_placement.form)},
                   {"identification", to_string(s.ident)},
                   {"converged", s.converged},
                   {"estimate_valid", s.estimate_valid},
                   {"saturated", s.saturated},
                   {"p_trace", number(s.p_trace)},
                   {"excitation", number(s.excitation)},
                   {"health", to_string(r.health)},
                   {"fault", r.health == LoopHealth::fault
                                 ? json{{"reason", to_string(r.fault)}, {"io", to_string(r.io)}}
                                 : json(nullptr)}};
  out["poles"] = poles_json(s, settings);
  out["applied_seq"] = r.applied_seq;
  return out;
}

json ControlServer::config() {
  std::lock_guard lock(settings_mutex_);
  json out = to_json(settings_);
  if (plant_) out["plant"] = to_json(*plant_);
  return out;
}

json ControlServer::health() {
  std::string health = "starting";
  {
    std::lock_guard lock(state_mutex_);
    if (latest_) health = to_string(latest_->health);
  }
  return {{"ok", rt_->running()}, {"driver", driver_->name()}, {"loop_running", rt_->running()}, {"health", health},
          {"version", SELFTUNE_VERSION}};
}

std::string ControlServer::metrics() {
  std::ostringstream out;
  out.precision(9);
  std::lock_guard lock(state_mutex_);
  out << "# HELP selftune_loop_period_seconds Configured sample period.\n"
      << "# TYPE selftune_loop_period_seconds gauge\n"
      << "selftune_loop_period_seconds " << options_.period_s << "\n"
      << "# HELP selftune_loop_jitter_seconds Wake-up latency after each deadline.\n"
      << "# TYPE selftune_loop_jitter_seconds summary\n"
      << "selftune_loop_jitter_seconds{quantile=\"0.5\"} " << jitter_.quantile_s(0.5) << "\n"
      << "selftune_loop_jitter_seconds{quantile=\"0.99\"} " << jitter_.quantile_s(0.99) << "\n"
      << "selftune_loop_jitter_seconds{quantile=\"1\"} " << jitter_.max_s() << "\n"
      << "selftune_loop_jitter_seconds_sum " << jitter_.sum_s() << "\n"
      << "selftune_loop_jitter_seconds_count " << jitter_.count() << "\n"
      << "# HELP selftune_loop_jitter_max_seconds Largest wake-up latency.\n"
      << "# TYPE selftune_loop_jitter_max_seconds gauge\n"
      << "selftune_loop_jitter_max_seconds " << jitter_.max_s() << "\n"
      << "# HELP selftune_loop_overruns_total Deadlines missed.\n"
      << "# TYPE selftune_loop_overruns_total counter\n"
      << "selftune_loop_overruns_total " << overruns_total_ << "\n"
      << "# HELP selftune_loop_late_samples_total Samples that missed one deadline or more (one stall, however long).\n"
      << "# TYPE selftune_loop_late_samples_total counter\n"
      << "selftune_loop_late_samples_total " << late_samples_total_ << "\n"
      << "# HELP selftune_loop_compute_seconds Time from wake-up to the output written.\n"
      << "# TYPE selftune_loop_compute_seconds summary\n"
      << "selftune_loop_compute_seconds{quantile=\"0.5\"} " << compute_.quantile_s(0.5) << "\n"
      << "selftune_loop_compute_seconds{quantile=\"0.99\"} " << compute_.quantile_s(0.99) << "\n"
      << "selftune_loop_compute_seconds{quantile=\"1\"} " << compute_.max_s() << "\n"
      << "selftune_loop_compute_seconds_sum " << compute_.sum_s() << "\n"
      << "selftune_loop_compute_seconds_count " << compute_.count() << "\n"
      << "# HELP selftune_stream_clients Connected stream clients.\n"
      << "# TYPE selftune_stream_clients gauge\n"
      << "selftune_stream_clients " << hub_.clients() << "\n"
      << "# HELP selftune_stream_clients_dropped_total Stream clients dropped for not keeping up.\n"
      << "# TYPE selftune_stream_clients_dropped_total counter\n"
      << "selftune_stream_clients_dropped_total " << hub_.dropped_total() << "\n"
      << "# HELP selftune_samples_total Samples the loop has produced.\n"
      << "# TYPE selftune_samples_total counter\n"
      << "selftune_samples_total " << records_total_ << "\n"
      << "# HELP selftune_records_dropped_total Samples lost between the loop and the publisher.\n"
      << "# TYPE selftune_records_dropped_total counter\n"
      << "selftune_records_dropped_total " << rt_->dropped_records() << "\n"
      << "# HELP selftune_loop_fault 1 while the loop is in the fault state.\n"
      << "# TYPE selftune_loop_fault gauge\n"
      << "selftune_loop_fault " << ((latest_ && latest_->health == LoopHealth::fault) ? 1 : 0) << "\n";
  return out.str();
}

std::shared_ptr<const std::string> ControlServer::hello_event() {
  return std::make_shared<std::string>("retry: 1000\nevent: status\ndata: " + state().dump() + "\n\n");
}

}  // namespace selftune
