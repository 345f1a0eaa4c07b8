#pragma once
// Recorded runs: a step, a PRBS identification or a plain recording, each logged to its own
// CSV file with a JSON metadata file beside it in the log folder. Owns the runs and the open
// log under its one mutex, and calls the settings store (to start and end a run) only with
// that mutex released. Storage never fails silently: a run that cannot start changes nothing,
// a run whose log cannot be written ends as `failed` with the reason, metadata is replaced
// only by a complete file, and ids are never reused.

#include <nlohmann/json.hpp>

#include <chrono>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "server/csv_log.hpp"
#include "server/experiment.hpp"
#include "server/rt_loop.hpp"
#include "server/settings_store.hpp"
#include "server/step_metrics.hpp"

namespace selftune {

enum class RunState : std::uint8_t {
  pending,      ///< started; waiting for the loop to apply its commands
  recording,
  done,
  failed,       ///< the log could not be written: `failure` says why
  interrupted,  ///< the server stopped (or died) during it, or a STOP or fault ended an experiment
  cancelled,    ///< POST /api/runs/{id}/cancel; its log is kept
};
const char* to_string(RunState state);
std::optional<RunState> run_state_from_string(const std::string& text);

/// An experiment run's event: submitted when the loop is one sample before it.
struct ScheduledEvent {
  LiveExperiment::Event event;
  std::uint64_t seq = 0;        ///< its command; 0 until submitted
  std::int64_t applied_n = -1;  ///< the first sample run with it
};

struct RunRecord {
  int id = 0;
  std::string kind;  ///< "step", "prbs", "record" or "experiment"
  nlohmann::json request;
  RunState state = RunState::pending;
  std::string failure;            ///< why a failed run failed
  std::uint64_t start_seq = 0;    ///< the command that starts it; 0 until queued
  std::int64_t samples_wanted = 0;
  std::int64_t samples_written = 0;  ///< rows on disk
  std::int64_t first_sample = -1;
  std::string log_file;  ///< file name inside the log folder
  std::string created;   ///< ISO 8601 UTC
  /// Wall time, ms since 1970 UTC: of its first sample, and of its last (or of the moment it
  /// was cancelled or interrupted). Unset until then.
  std::optional<std::int64_t> started_at_ms, ended_at_ms;
  nlohmann::json summary = nlohmann::json::object();
  nlohmann::json end_command;  ///< applied when the run ends (may be null)
  double setpoint_before = 0.0;  ///< the setpoint the run started from
  // An experiment's schedule: events[next_event..] are still to come.
  std::vector<ScheduledEvent> events;
  std::size_t next_event = 0;
  std::vector<LiveExperiment::Event> first_sample_events;  ///< sent with its first command
  std::int64_t first_monotonic_ns = 0;                     ///< CLOCK_MONOTONIC of its first sample
  /// Its own last command, and whether it left mode off: mode off by any later command is a
  /// person's, and ends it (the experiment's next event must not start the motor).
  std::uint64_t own_seq = 0;
  bool own_mode_off = false;
  std::uint64_t own_offs = 0;  ///< Snapshot::offs after its own last command
  std::string ended_by;       ///< what ended it early

  [[nodiscard]] bool active() const { return state == RunState::pending || state == RunState::recording; }
};

class RunRecorder {
 public:
  /// Called with no lock held whenever a run changes state (for the stream).
  using StateListener = std::function<void(const nlohmann::json& run)>;

  /// Lists the runs already in `log_dir` (an unfinished one becomes `interrupted`, with the
  /// rows its log really holds). A folder that cannot be created or read is reported by
  /// storage(), not fatal: the loop runs without recorded runs until it can.
  RunRecorder(std::filesystem::path log_dir, double period_s, std::string driver_description, SettingsStore& settings);
  ~RunRecorder();

  void set_listener(StateListener listener);

  /// POST /api/runs. Throws InputError (bad request), BusyError (a run is active) or
  /// StorageError (its files cannot be created); in each case nothing has changed.
  nlohmann::json start(const nlohmann::json& request);
  /// From the publisher: log the batch, advance the active run.
  void observe(const std::vector<LoopRecord>& records, const SettingsStore::Snapshot& settings);
  /// At shutdown: the active run, if any, ends as interrupted with its log complete.
  void interrupt_active();

  /// Every run, oldest first, with summaries (the list before paging, kept for one release).
  [[nodiscard]] nlohmann::json list() const;
  /// Newest first: at most `limit` runs with an id below `before` (0: any), with or without
  /// their summaries; {"runs": [...], "next_before": id to pass as `before` for more, or null}.
  [[nodiscard]] nlohmann::json page(int limit, int before, bool summaries) const;
  /// POST /api/runs/{id}/cancel: ends the active run as cancelled, its log kept, and applies its
  /// end command (a PRBS run's PRBS off). Throws NotFoundError, or BusyError when it has ended.
  nlohmann::json cancel(int id);
  /// Calls `done` with the run once it has ended, or as it stands after `timeout` (checked at
  /// every publish round, by expire_waiters) or at shutdown; at once if it has ended already.
  /// Throws NotFoundError, or UnavailableError with kMaxWaiters waits pending.
  using Clock = std::chrono::steady_clock;
  static constexpr std::size_t kMaxWaiters = 32;
  void when_ended(int id, Clock::duration timeout, std::function<void(nlohmann::json)> done);
  /// When the loop takes the sample before an experiment's next event (CLOCK_MONOTONIC ns,
  /// ignoring skipped deadlines): the publisher runs a round just after it, so that the event
  /// is queued in time for its sample even at fast rates. nullopt: none is coming.
  [[nodiscard]] std::optional<std::int64_t> next_event_due_ns() const;
  /// From the publisher at every round: answers the waits that ran out.
  void expire_waiters(Clock::time_point now = Clock::now());
  [[nodiscard]] std::optional<nlohmann::json> get(int id) const;
  [[nodiscard]] std::optional<std::filesystem::path> log_path(int id) const;
  /// The active run's JSON, or null.
  [[nodiscard]] nlohmann::json active() const;
  /// {"ok": bool, "error": string or null, "log_dir": path}: the log folder as last seen.
  [[nodiscard]] nlohmann::json storage() const;

 private:
  struct Plan;
  Plan plan_run(const nlohmann::json& request) const;
  void load_previous_locked();
  /// Writes run-<id>.json atomically. Throws StorageError; the old file is then untouched.
  void save_meta_locked(const RunRecord& run) const;
  /// save_meta_locked, recording a failure instead of throwing.
  void try_save_meta_locked(RunRecord& run);
  /// Ends the active run; returns its end command (null if none) for the caller to submit.
  nlohmann::json finish_locked(RunRecord& run, RunState state, const SettingsStore::Snapshot* settings);
  void fail_locked(RunRecord& run, const std::string& reason, const SettingsStore::Snapshot* settings,
                   nlohmann::json& end_command);
  RunRecord* active_locked();
  [[nodiscard]] nlohmann::json run_json(const RunRecord& run) const;
  void notify(const std::vector<nlohmann::json>& changed);
  void submit_end(const nlohmann::json& end_command);
  /// An experiment's due events, after observe() released the lock.
  void submit_events(int run_id, const std::vector<std::size_t>& due, std::vector<nlohmann::json>& changed);
  void end_experiment_locked(RunRecord& run, const std::string& why);
  struct Waiter {
    int id;
    Clock::time_point deadline;
    std::function<void(nlohmann::json)> done;
  };
  /// The waits on runs that are no longer active, or that ran out, taken out with their answers.
  std::vector<std::pair<Waiter, nlohmann::json>> take_waiters_locked(Clock::time_point now, bool all);
  static void answer(std::vector<std::pair<Waiter, nlohmann::json>>& waiters);

  const std::filesystem::path log_dir_;
  const double period_s_;
  const std::string driver_description_;
  SettingsStore& settings_;

  mutable std::mutex mutex_;
  std::vector<RunRecord> runs_;
  int next_id_ = 1;
  std::unique_ptr<CsvLog> log_;
  std::optional<StepTracker> steps_;
  bool prbs_seen_ = false;  ///< a sample of the active run had a PRBS part
  nlohmann::json designed_step_;  ///< of the active step run, from its first sample's estimate
  bool in_fault_ = false;
  std::string storage_error_;
  StateListener listener_;
  std::vector<Waiter> waiters_;
};

}  // namespace selftune
