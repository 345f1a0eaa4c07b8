#pragma once
// The authoritative settings of the running loop: what it has, or is about to have once the
// queued commands are applied, and the sequence number of each command. Commands are parsed
// against the current settings, queued for the real-time thread and recorded as the newest
// settings in one step under this class's one mutex. While holding it, submit() calls only
// RealtimeLoop::submit/force_off, which take the loop's queue lock and nothing else (a leaf),
// so no other lock order exists. Completion callbacks are always called with no lock held.

#include <nlohmann/json.hpp>

#include <chrono>
#include <cstdint>
#include <functional>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "server/json_settings.hpp"
#include "server/rt_loop.hpp"

namespace selftune {

class SettingsStore {
 public:
  using Clock = std::chrono::steady_clock;
  /// Called once: true when the loop has applied the command, false on timeout or shutdown.
  using AppliedCallback = std::function<void(bool applied)>;

  /// A latched STOP: mode off, and every mode but off refused until an explicit resume, so
  /// that commands queued before the STOP (a script's pipeline, a retry) cannot restart the
  /// motor after it (as an emergency stop's reset must not restart a machine either).
  struct Stopped {
    std::string by;  ///< "dashboard", "signal", "api", "fault: sensor_read", ...
    std::string at;  ///< ISO 8601 UTC
  };

  struct Snapshot {
    LoopSettings settings;
    std::optional<SimPlantSettings> plant;  ///< set with the simulator only
    std::optional<Stopped> stopped;         ///< set while a STOP is latched
    std::uint64_t seq = 0;                  ///< the command that made these settings (0: none yet)
    /// Commands so far that left mode off (every STOP among them): a STOP, a resume and a new
    /// mode between two looks at the snapshot still show here.
    std::uint64_t offs = 0;
  };

  /// Which keys a body may hold besides settings.
  enum class Scope {
    config,   ///< PATCH /api/config: settings only
    command,  ///< POST /api/commands: settings and actions (reset_estimator, clear_fault, inject)
    run,      ///< a recorded run's own commands: an array of settings objects, possibly empty
  };

  /// The settings a command produces, validated; `rt` is what the loop will be sent.
  struct Parsed {
    RtCommand rt;
    Snapshot result;
    bool only_mode_off = false;  ///< nothing but {"mode": "off"} or a STOP: may bypass a full queue
    bool wake = false;           ///< and is a person's: the loop takes it between samples, at once
    bool stop = false;           ///< {"stop": true}: latch
    bool resume = false;         ///< {"resume": true}: release the latch
  };

  /// `require_commissioning`: modes other than off are refused until set_commissioned(true)
  /// (hardware: a passed commissioning check for this configuration). On hardware the start-up
  /// settings' voltage limit and safety limits (which the config must name) are also ceilings:
  /// a command or an experiment may tighten them, never loosen them.
  SettingsStore(const LoopSettings& settings, std::optional<SimPlantSettings> plant, RealtimeLoop& loop,
                bool require_commissioning = false);

  /// Parses `body` against the current settings without changing anything. Throws InputError.
  Parsed validate(const nlohmann::json& body, Scope scope, const std::string& prefix = "") const;
  struct Submitted {
    std::uint64_t seq = 0;
    Snapshot settings;  ///< the settings this command produced
  };
  /// Parses, queues and records `body`. Throws InputError (and nothing changes) or BusyError
  /// when the loop's queue is full.
  Submitted submit(const nlohmann::json& body, Scope scope, const std::string& prefix = "");
  /// Checked under the store's lock just before a command is queued, and throws to refuse it:
  /// for a command planned earlier (an experiment's event), that nothing since forbids it (a
  /// STOP, a fault, mode off from a person). Must call no other class.
  using Precondition = std::function<void(const Snapshot& current, const std::optional<std::string>& fault)>;
  Submitted submit(const nlohmann::json& body, Scope scope, const std::string& prefix, const Precondition& precondition);
  /// A latched STOP (POST /api/stop, SIGUSR1, a fault): mode off, never refused, even with the
  /// queue full; applied after every command queued before it. `by` says who stopped it.
  Submitted stop(const std::string& by);

  [[nodiscard]] Snapshot snapshot() const;
  void set_commissioned(bool passed);
  /// The loop's fault as last published (nullopt: none). While there is one, a resume is
  /// refused unless the same command clears the fault: a STOP released under a fault would let
  /// a later clear_fault start the motor by itself.
  void set_fault(std::optional<std::string> reason);
  [[nodiscard]] bool commissioned() const;
  [[nodiscard]] bool requires_commissioning() const { return require_commissioning_; }
  [[nodiscard]] std::uint64_t last_submitted() const;

  /// Calls `done` once command `seq` is applied, or with false after `timeout` (checked at
  /// every publish, so within one publish interval) or at shutdown. May call it at once.
  void when_applied(std::uint64_t seq, Clock::duration timeout, AppliedCallback done);
  /// The same, blocking; for threads that may wait (the signal thread).
  bool wait_applied(std::uint64_t seq, Clock::duration timeout);

  /// From the publisher: the loop has applied every command up to `seq`.
  void applied(std::uint64_t seq, Clock::time_point now = Clock::now());
  /// Fails every waiter; later waits fail at once.
  void shutdown();

 private:
  struct Waiter {
    std::uint64_t seq;
    Clock::time_point deadline;
    AppliedCallback done;
  };
  Parsed parse_locked(const nlohmann::json& body, Scope scope, const std::string& prefix) const;
  /// Throws InputError naming prefix + the field when `settings` loosen the rig's limits.
  void check_rig_limits(const LoopSettings& settings, const std::string& prefix) const;
  /// A mode other than off, for a run's element: refused while a STOP is latched (BusyError) or
  /// before the commissioning check (InputError).
  void check_mode_allowed(Mode mode, const std::string& prefix) const;
  std::uint64_t queue_locked(Parsed& parsed);

  RealtimeLoop& loop_;
  const bool require_commissioning_;
  const LoopSettings rig_limits_;  ///< the start-up settings, as ceilings (with require_commissioning_)
  mutable std::mutex mutex_;
  bool commissioned_ = false;
  std::optional<std::string> fault_;
  Snapshot current_;
  std::uint64_t next_seq_ = 1;
  std::uint64_t applied_seq_ = 0;
  bool shut_down_ = false;
  std::vector<Waiter> waiters_;
};

}  // namespace selftune
