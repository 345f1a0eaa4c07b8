#pragma once
// What the loop has done, as the publisher saw it: the latest record and the timing statistics
// under this class's one lock, and the JSON and Prometheus views built from snapshots of it
// and of the other parts (settings, runs, stream clients), none of them locked while building.

#include <nlohmann/json.hpp>

#include <cmath>
#include <cstdint>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "server/rt_loop.hpp"
#include "server/settings_store.hpp"
#include "server/timing_stats.hpp"

namespace selftune {

/// Loop timing and the latest record, copied out under the lock.
struct LoopSnapshot {
  std::optional<LoopRecord> latest;
  std::int64_t records_total = 0;
  std::uint64_t overruns_total = 0;
  std::uint64_t late_samples_total = 0;  ///< samples that missed one deadline or more
  double jitter_p50_s = 0, jitter_p99_s = 0, jitter_max_s = 0, jitter_sum_s = 0;
  std::uint64_t jitter_count = 0;
  double compute_p50_s = 0, compute_p99_s = 0, compute_max_s = 0, compute_sum_s = 0;
  std::uint64_t compute_count = 0;
  /// Loop time at which the estimate last became converged; NaN while it is not.
  double converged_since_t = NAN;
};

class StatusView {
 public:
  /// From the publisher: a batch of records, oldest first (not empty).
  void update(const std::vector<LoopRecord>& records);
  [[nodiscard]] LoopSnapshot snapshot() const;
  [[nodiscard]] std::optional<LoopRecord> latest() const;

 private:
  mutable std::mutex mutex_;
  std::optional<LoopRecord> latest_;
  std::int64_t records_total_ = 0;
  std::uint64_t overruns_total_ = 0;
  std::uint64_t late_samples_total_ = 0;
  LatencyHistogram jitter_;
  LatencyHistogram compute_;
  double converged_since_t_ = NAN;
};

/// Facts fixed at start-up, for the views.
struct ServerFacts {
  double period_s = 0.05;
  std::string driver_name;
  std::string driver_description;
  bool sched_fifo = false;
  bool memory_locked = false;
  int rt_cpu = -1;
  std::int64_t monotonic_to_wall_ns = 0;  ///< CLOCK_REALTIME - CLOCK_MONOTONIC at start
  std::string instance;                   ///< random per process: tells a restarted server apart
};

/// Everything GET /api/state shows, gathered before building.
struct StateInputs {
  const ServerFacts* facts = nullptr;
  LoopSnapshot loop;
  SettingsStore::Snapshot settings;
  nlohmann::json active_run;  ///< null when none
  std::size_t stream_clients = 0;
  bool loop_running = false;
  std::uint64_t dropped_records = 0;
  nlohmann::json storage;  ///< {"ok", "error"} of the log folder
  nlohmann::json commissioning;  ///< the commissioning store's state
};

/// A finite number for JSON (NaN and infinities are not JSON): null otherwise.
nlohmann::json json_number(double v);
/// A record's fault: reason, driver status and, when known, the system error ("ETIME").
nlohmann::json fault_json(const LoopRecord& r);
/// The sample's values as /api/state shows them.
nlohmann::json sample_json(const Sample& s);
/// The simulator's exact ZOH parameters at Ts, truncated to the estimator's order.
nlohmann::json true_parameters(const SimPlantSettings& plant, double Ts, int order);

nlohmann::json state_json(const StateInputs& in);
/// The stream's samples event data for a batch of records (not empty): columns of numbers.
/// `server` identifies this server process, so a client tells a restarted server's samples
/// from the old one's even when their times overlap.
std::string samples_json(const std::vector<LoopRecord>& records, std::int64_t monotonic_to_wall_ns,
                         const std::string& server);
/// The stream's numeric columns for an estimator of this order (2 or 3), in a fixed order:
/// t, r, y, u, u_c, prbs, e, p_trace, excitation, a1.., b1.., a1_std.., b1_std.., beta0..,
/// alpha (alpha2), wall_ms, ident.
std::vector<std::string> stream_column_names(int order);
/// One record as the columns of that order (NaN where there is no number): `out` has room
/// for them all.
void stream_row(const LoopRecord& r, int order, std::int64_t monotonic_to_wall_ns, double* out);
/// A column's value for JSON: ident as an integer, the rest as json_number.
nlohmann::json stream_value(const std::string& column, double v);
/// What decides whether a status event is due: changes of what a user watches.
std::string status_signature(const LoopRecord& last);

struct MetricsInputs {
  double period_s = 0;
  LoopSnapshot loop;
  std::size_t stream_clients = 0;
  std::size_t stream_clients_dropped = 0;
  std::uint64_t dropped_records = 0;
  std::uint64_t publisher_errors = 0;
  std::uint64_t http_connections = 0;
  std::uint64_t http_connections_evicted = 0;
};
std::string metrics_text(const MetricsInputs& in);

}  // namespace selftune
