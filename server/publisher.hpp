#pragma once
// The publisher thread: about 20 times a second it drains the real-time loop's record ring and
// feeds, in this order, the status view, the run recorder, the sample history, the stream hub
// (after the history: a client's snapshot of it then joins the broadcasts), and the settings
// store's "applied" acknowledgements (so a client told "applied" then reads a state that
// shows it). It holds no lock of its own; every part it calls locks only itself. Nothing that
// goes wrong in a part ends the thread: it is counted, reported once on stderr and skipped.

#include <atomic>
#include <chrono>
#include <cstdint>
#include <functional>
#include <string>
#include <thread>

#include "server/rt_loop.hpp"
#include "server/commissioning_store.hpp"
#include "server/run_recorder.hpp"
#include "server/sample_history.hpp"
#include "server/settings_store.hpp"
#include "server/status_view.hpp"
#include "server/stream_hub.hpp"

namespace selftune {

class Publisher {
 public:
  struct Parts {
    RealtimeLoop& loop;
    SettingsStore& settings;
    StatusView& status;
    RunRecorder& runs;
    CommissioningStore& commissioning;
    SampleHistory& history;
    StreamHub& hub;
    /// The stream's status event (the whole state, as JSON text), built when what a user
    /// watches changed.
    std::function<std::string()> status_json;
    std::int64_t monotonic_to_wall_ns = 0;
    std::string instance;  ///< this process's id, in every samples event
    double publish_hz = 20.0;
    /// Acknowledge a STOP the loop applied between samples without waiting for the next sample
    /// (and the state that shows it): worth it only where samples are far apart.
    bool early_acks = false;
    /// A status event at least once a second (loop timing, poles and run progress change
    /// without a change of state), so that a dashboard needs no polling: this interval, plus
    /// at most one publish round (50 ms).
    double status_interval_s = 0.9;
  };

  explicit Publisher(Parts parts) : parts_(std::move(parts)) {}
  ~Publisher() { stop(); }
  Publisher(const Publisher&) = delete;
  Publisher& operator=(const Publisher&) = delete;

  void start();
  /// One last round for the records still in the ring, then the thread ends. Idempotent.
  void stop();

  [[nodiscard]] std::uint64_t errors() const { return errors_.load(); }

 private:
  void main();
  void round(std::vector<LoopRecord>& batch);

  Parts parts_;
  std::thread thread_;
  std::atomic<bool> running_{false};
  std::atomic<std::uint64_t> errors_{0};
  std::string last_status_;
  std::chrono::steady_clock::time_point last_status_sent_{};
  std::uint64_t last_applied_ = 0;
  std::uint32_t last_faults_entered_ = 0;
};

}  // namespace selftune
