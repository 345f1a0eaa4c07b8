#pragma once
// Everything of `selftune serve` except HTTP, as a thin facade over the parts of
// ARCHITECTURE.md "Server classes": the real-time loop, the settings store, the publisher,
// the run recorder, the stream hub and the status view. Each part owns its data and its one
// lock and never calls another part while holding it; this class owns no lock at all, so it
// cannot add a lock order. All public methods are thread-safe and none blocks the loop.

#include <nlohmann/json.hpp>

#include <cstdint>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>

#include "server/commissioning_store.hpp"
#include "server/experiment_service.hpp"
#include "server/preset_store.hpp"
#include "server/publisher.hpp"
#include "server/rt_loop.hpp"
#include "server/run_recorder.hpp"
#include "server/sample_history.hpp"
#include "server/settings_store.hpp"
#include "server/status_view.hpp"
#include "server/stream_hub.hpp"

namespace selftune {

struct ServeOptions {
  std::string driver = "sim";
  double period_s = 0.05;  ///< 0.0005 .. 1 s
  std::string bind = "127.0.0.1";
  int port = 8080;  ///< 0: any free port (printed at start-up)
  std::string log_dir = "selftune-logs";
  std::string token;                       ///< required for write endpoints when set
  std::vector<std::string> allowed_hosts;  ///< Host names beyond this machine's (a reverse proxy)
  std::string web_dir;                     ///< static dashboard files
  bool try_realtime = true;
  std::size_t max_stream_clients = 64;  ///< 1 .. 1000
  double publish_hz = 20.0;             ///< stream batches per second, whatever the loop rate
  int rt_cpu = -1;                      ///< pin the loop thread to this CPU (-1: no pinning)
  int max_overruns = 3;  ///< consecutive overrunning samples (or one stall of as many periods) that fault
  /// Hardware: modes other than off wait for a passed commissioning check of this configuration.
  bool require_commissioning = false;
  std::string rig_fingerprint;  ///< identifies the configuration a commissioning result belongs to
  /// Simulator only: the first this many seconds of loop time run as fast as the machine
  /// allows (a demo starts identified; a test gets minutes of history in seconds).
  double fast_forward_s = 0.0;
};

class ControlServer {
 public:
  ControlServer(const ServeOptions& options, const LoopSettings& settings, std::optional<SimPlantSettings> plant,
                std::unique_ptr<Driver> driver);
  ~ControlServer();

  /// Configures the driver, starts the loop and the publisher. Throws DriverError.
  RealtimeStatus start();
  /// Output to 0 V first, then the remaining records are logged, the active run is ended as
  /// interrupted, every file is closed and every stream ends. Idempotent.
  void stop();

  /// POST /api/commands (Scope::command) and PATCH /api/config (Scope::config): the command's
  /// sequence number and the settings it produced; the caller may wait for it with
  /// settings().when_applied. Throws InputError (nothing changed) or BusyError.
  SettingsStore::Submitted submit(const nlohmann::json& body, SettingsStore::Scope scope);
  /// A latched STOP at 0 V, never refused (POST /api/stop, SIGUSR1 and `selftune stop`).
  SettingsStore::Submitted stop(const std::string& by) { return settings_.stop(by); }
  /// Last resort from a fatal error on any thread: 0 V through the driver now. Never throws.
  void emergency_stop() noexcept { rt_->emergency_stop(); }

  [[nodiscard]] nlohmann::json state() const;
  [[nodiscard]] nlohmann::json config() const;
  [[nodiscard]] nlohmann::json health() const;
  [[nodiscard]] MetricsInputs metrics_inputs() const;

  /// Null when the stream-client cap is reached; the first event is the current state, then,
  /// with `with_history`, the sample history's events (ending with history_end).
  std::shared_ptr<EventSource> connect_stream(bool with_history = false);

  SettingsStore& settings() { return settings_; }
  RunRecorder& runs() { return *runs_; }
  PresetStore& presets() { return *presets_; }
  ExperimentService& experiments() { return experiments_; }
  [[nodiscard]] const ServeOptions& options() const { return options_; }
  /// How long a command's answer waits for the loop to apply it.
  [[nodiscard]] std::chrono::milliseconds apply_timeout() const;

 private:
  ServeOptions options_;
  std::unique_ptr<Driver> driver_;
  std::unique_ptr<RealtimeLoop> rt_;
  SettingsStore settings_;
  StatusView status_;
  StreamHub hub_;
  std::unique_ptr<SampleHistory> history_;
  std::unique_ptr<RunRecorder> runs_;
  std::unique_ptr<CommissioningStore> commissioning_;
  std::unique_ptr<PresetStore> presets_;
  ExperimentService experiments_;
  std::unique_ptr<Publisher> publisher_;
  ServerFacts facts_;
  bool started_ = false;
  bool stopped_ = false;
};

}  // namespace selftune
