#pragma once
// Everything of `selftune serve` except HTTP: the authoritative settings, the real-time loop,
// the publisher thread (records -> stream, run logs, state snapshot, timing statistics) and
// the recorded runs. All public methods are thread-safe and none blocks the real-time thread.

#include <nlohmann/json.hpp>

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "server/csv_log.hpp"
#include "server/json_settings.hpp"
#include "server/rt_loop.hpp"
#include "server/step_metrics.hpp"
#include "server/stream_hub.hpp"
#include "server/timing_stats.hpp"

namespace selftune {

struct ServeOptions {
  std::string driver = "sim";
  double period_s = 0.05;  ///< 0.0005 .. 1 s
  std::string bind = "127.0.0.1";
  int port = 8080;  ///< 0: any free port (printed at start-up)
  std::string log_dir = "selftune-logs";
  std::string token;    ///< required for write endpoints when set
  std::string web_dir;  ///< static dashboard files
  bool try_realtime = true;
  std::size_t max_stream_clients = 64;
  double publish_hz = 20.0;  ///< stream batches per second, whatever the loop rate
  int rt_cpu = -1;           ///< pin the loop thread to this CPU (-1: no pinning)
  int max_overruns = 3;      ///< consecutive overrunning samples (or one stall of as many periods) that fault
};

/// A recorded run: a step or a PRBS identification, logged to its own CSV file.
struct RunRecord {
  int id = 0;
  std::string kind;  ///< "step", "prbs" or "record"
  nlohmann::json request;
  std::string state = "pending";  ///< pending, recording, done, interrupted
  std::uint64_t start_seq = 0;    ///< the command that starts it
  std::int64_t samples_wanted = 0;
  std::int64_t samples_written = 0;
  std::int64_t first_sample = -1;
  std::string log_file;  ///< file name inside the log folder
  std::string created;   ///< ISO 8601 UTC
  nlohmann::json summary = nlohmann::json::object();
  nlohmann::json end_command;  ///< applied when the run ends (may be null)
};

class ControlServer {
 public:
  ControlServer(const ServeOptions& options, const LoopSettings& settings, std::optional<SimPlantSettings> plant,
                std::unique_ptr<Driver> driver);
  ~ControlServer();

  /// Starts the loop and the publisher. Throws DriverError.
  RealtimeStatus start();
  /// Output to 0 V first, then the remaining records are logged and every file is closed.
  void stop();

  struct CommandResult {
    std::uint64_t seq = 0;
    bool applied = false;  ///< the loop took it within the wait
    nlohmann::json settings;
  };
  /// POST /api/commands (with `actions`: reset_estimator, clear_fault) and PATCH /api/config
  /// (settings only). Throws InputError and then changes nothing.
  CommandResult submit(const nlohmann::json& body, bool actions);

  nlohmann::json state();
  nlohmann::json config();
  nlohmann::json health();
  std::string metrics();

  /// POST /api/runs. Throws InputError; std::runtime_error("busy") when a run is active.
  nlohmann::json start_run(const nlohmann::json& request);
  nlohmann::json list_runs();
  std::optional<nlohmann::json> run(int id);
  /// The log of run `id` inside the log folder, if it exists.
  std::optional<std::filesystem::path> run_log(int id);

  StreamHub& hub() { return hub_; }
  /// The first event a new stream client gets: the current state.
  std::shared_ptr<const std::string> hello_event();
  [[nodiscard]] const ServeOptions& options() const { return options_; }
  [[nodiscard]] const Driver& driver() const { return *driver_; }
  RealtimeLoop& realtime() { return *rt_; }

 private:
  void publisher_main();
  void publish(const std::vector<LoopRecord>& records);
  void observe_runs(const std::vector<LoopRecord>& records);
  void finish_run(RunRecord& run, const std::string& state);
  void load_previous_runs();
  void save_run_meta(const RunRecord& run);
  /// The server's own command keys, taken out before the loop's parser sees the rest.
  struct ServerActions {
    bool clear_fault = false;
    std::optional<SensorFault> sensor_fault;  ///< simulator only
    double stall_s = 0.0;                      ///< simulator only
  };
  std::uint64_t submit_parsed(const ParsedCommand& command, const ServerActions& actions);
  nlohmann::json state_locked();
  nlohmann::json run_json(const RunRecord& run) const;

  ServeOptions options_;
  std::unique_ptr<Driver> driver_;
  std::unique_ptr<RealtimeLoop> rt_;
  StreamHub hub_;

  // Authoritative settings: what the loop has or is about to have.
  std::mutex settings_mutex_;
  LoopSettings settings_;
  std::optional<SimPlantSettings> plant_;
  std::uint64_t next_seq_ = 1;

  // Publisher state, shared with the HTTP threads under state_mutex_.
  std::mutex state_mutex_;
  std::condition_variable applied_;
  std::optional<LoopRecord> latest_;
  std::uint64_t applied_seq_ = 0;
  std::int64_t records_total_ = 0;
  std::uint64_t overruns_total_ = 0;
  std::uint64_t late_samples_total_ = 0;  ///< samples that missed one deadline or more
  LatencyHistogram jitter_;
  LatencyHistogram compute_;
  std::int64_t monotonic_to_wall_ns_ = 0;
  std::vector<std::string> realtime_warnings_;
  bool sched_fifo_ = false;
  bool memory_locked_ = false;
  int rt_cpu_ = -1;

  std::mutex runs_mutex_;
  std::vector<RunRecord> runs_;
  int next_run_id_ = 1;
  std::unique_ptr<CsvLog> run_log_;
  std::optional<StepTracker> run_steps_;
  bool run_in_fault_ = false;

  std::thread publisher_;
  std::atomic<bool> publishing_{false};
  std::string last_status_;
};

}  // namespace selftune
