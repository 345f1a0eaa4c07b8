#include "server/control_server.hpp"

#include <algorithm>
#include <cmath>
#include <ctime>

#include <unistd.h>

namespace selftune {

using nlohmann::json;

namespace {

std::int64_t clock_ns(clockid_t clock) {
  timespec ts{};
  clock_gettime(clock, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

RtOptions rt_options(const ServeOptions& options) {
  RtOptions rt;
  rt.period_s = options.period_s;
  rt.try_realtime = options.try_realtime;
  rt.cpu = options.rt_cpu;
  rt.max_consecutive_overruns = options.max_overruns;
  rt.fast_forward_samples = std::llround(options.fast_forward_s / options.period_s);
  return rt;
}

}  // namespace

ControlServer::ControlServer(const ServeOptions& options, const LoopSettings& settings,
                             std::optional<SimPlantSettings> plant, std::unique_ptr<Driver> driver)
    : options_(options),
      driver_(std::move(driver)),
      rt_(std::make_unique<RealtimeLoop>(settings, *driver_, rt_options(options))),
      settings_(settings, std::move(plant), *rt_, options.require_commissioning),
      hub_(options.max_stream_clients, 200) {
  facts_.period_s = options.period_s;
  facts_.instance = fingerprint_of(std::to_string(clock_ns(CLOCK_REALTIME)) + " " + std::to_string(getpid()));
  facts_.driver_name = driver_->name();
  facts_.driver_description = driver_->description();
  runs_ = std::make_unique<RunRecorder>(options_.log_dir, options_.period_s, facts_.driver_description, settings_);
  commissioning_ = std::make_unique<CommissioningStore>(options_.log_dir, options_.rig_fingerprint,
                                                        options_.require_commissioning, settings_);
  presets_ = std::make_unique<PresetStore>(options_.log_dir, settings_);
  runs_->set_listener([this](const json& run) {
    hub_.broadcast(StreamEvent::make("run", run.dump()));
  });
}

ControlServer::~ControlServer() { stop(); }

RealtimeStatus ControlServer::start() {
  driver_->configure();
  facts_.driver_description = driver_->description();  // configure() may have learnt the board
  facts_.monotonic_to_wall_ns = clock_ns(CLOCK_REALTIME) - clock_ns(CLOCK_MONOTONIC);
  history_ = std::make_unique<SampleHistory>(SampleHistory::Limits{}, facts_.instance, facts_.monotonic_to_wall_ns);
  const RealtimeStatus status = rt_->start();
  facts_.sched_fifo = status.sched_fifo;
  facts_.memory_locked = status.memory_locked;
  facts_.rt_cpu = status.cpu;
  publisher_ = std::make_unique<Publisher>(Publisher::Parts{*rt_, settings_, status_, *runs_, *commissioning_, *history_, hub_,
                                                            [this] { return state().dump(); },
                                                            facts_.monotonic_to_wall_ns, facts_.instance,
                                                            options_.publish_hz,
                                                            options_.period_s >= 2.0 / options_.publish_hz});
  publisher_->start();
  started_ = true;
  return status;
}

void ControlServer::stop() {
  if (stopped_) return;
  stopped_ = true;
  rt_->stop();  // 0 V before anything else
  if (publisher_) publisher_->stop();  // logs what the loop produced up to its last sample
  runs_->interrupt_active();
  settings_.shutdown();  // requests waiting for an acknowledgement are answered now
  experiments_.shutdown();
  hub_.shutdown();
}

SettingsStore::Submitted ControlServer::submit(const json& body, SettingsStore::Scope scope) {
  return settings_.submit(body, scope);
}

std::chrono::milliseconds ControlServer::apply_timeout() const {
  // A few periods plus two publish intervals: the loop applies a command at its next sample,
  // the publisher sees the record within one interval.
  const double seconds = std::max(1.0, 5 * options_.period_s + 2.0 / options_.publish_hz);
  return std::chrono::milliseconds(static_cast<std::int64_t>(seconds * 1000));
}

json ControlServer::state() const {
  // Each part copied out under its own lock, one after another; then built with none held.
  StateInputs in;
  in.facts = &facts_;
  in.settings = settings_.snapshot();
  in.active_run = runs_->active();
  in.storage = runs_->storage();
  in.commissioning = commissioning_->state();
  in.stream_clients = hub_.clients();
  in.loop_running = rt_->running();
  in.dropped_records = rt_->dropped_records();
  in.loop = status_.snapshot();
  return state_json(in);
}

std::shared_ptr<EventSource> ControlServer::connect_stream(bool with_history) {
  // The browser's EventSource retries after a second, not its default three. A state at most
  // one publish interval old: the stream's next events bring it up to date anyway.
  auto hello = [this] { return StreamEvent::make("status", state().dump(), "retry: 1000\n"); };
  const std::chrono::milliseconds max_age(50);
  if (!with_history || !history_) return hub_.connect(hello, max_age);
  return hub_.connect(hello, max_age, [this] { return history_->snapshot(); });
}

json ControlServer::config() const {
  const auto snapshot = settings_.snapshot();
  json out = to_json(snapshot.settings);
  if (snapshot.plant) out["plant"] = to_json(*snapshot.plant);
  return out;
}

json ControlServer::health() const {
  const auto latest = status_.latest();
  const bool running = rt_->running();
  return {{"ok", running},
          {"driver", facts_.driver_name},
          {"driver_description", facts_.driver_description},
          {"loop_running", running},
          {"health", latest ? to_string(latest->health) : "starting"},
          {"stopped", settings_.snapshot().stopped.has_value()},
          {"storage", runs_->storage()},
          {"version", SELFTUNE_VERSION}};
}

MetricsInputs ControlServer::metrics_inputs() const {
  MetricsInputs in;
  in.period_s = options_.period_s;
  in.loop = status_.snapshot();
  in.stream_clients = hub_.clients();
  in.stream_clients_dropped = hub_.dropped_total();
  in.dropped_records = rt_->dropped_records();
  in.publisher_errors = publisher_ ? publisher_->errors() : 0;
  return in;
}

}  // namespace selftune
