#pragma once
// The headless experiment runner: the same SelfTuningLoop on virtual time with the simulator
// or an external plant (server/batch_plant.hpp), as fast as the CPU allows, with a JSON
// summary of what happened.

#include <nlohmann/json.hpp>

#include <array>
#include <atomic>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "core/sample.hpp"
#include "server/experiment.hpp"
#include "server/step_metrics.hpp"

namespace selftune {

/// One stretch of identification against a fixed true plant: it starts when identification
/// is switched on or the plant changes while it is on, and ends when either happens again.
struct IdentificationEpisode {
  double t_start = 0.0;
  double t_end = 0.0;
  std::optional<double> within_5pct;  ///< s after t_start from which the largest relative error stays < 5 %
  std::optional<double> within_2pct;
  double final_relative_error = 0.0;  ///< these three only when the true plant is known
};

/// One fall-back from the adaptive controller (core/response_monitor.hpp): the monitor found
/// the loop unlike its design at `t` for `reason`, and the supervisor handed back at `until`
/// (unset: not by the end of the run).
struct FallbackEpisode {
  double t = 0.0;  ///< s
  std::string reason;  ///< to_string(MonitorVerdict)
  std::optional<double> until;  ///< s
  bool reidentified = false;  ///< auto identified again on its own meanwhile (supervisor.reidentify)
};

/// The run's first fault. A safety check's (soft_limit, sensor_jump, sensor_stuck: core/
/// safety_monitor.hpp) holds the output at 0 V, as the server does, until an event clears it;
/// a plant that failed to answer (sensor_read, actuator_write) ends the run there.
struct RunFault {
  double t = 0.0;            ///< s, the sample that faulted
  std::int64_t sample = 0;
  std::string reason;        ///< as the server names it (to_string(FaultReason))
  std::string detail;        ///< the reading and the limit, or what the plant did ("... printed \"abc\": not a number")
};

struct RunSummary {
  std::string name;
  std::int64_t samples = 0;
  int order = 2;
  std::vector<double> final_estimates;  ///< [a1..aN, b1..bN]
  std::vector<double> final_estimates_std;  ///< their standard deviations, NaN if never updated
  /// The exact ZOH model of the plant at the end, truncated to the order; empty when the plant
  /// is not the simulator (an external plant's true parameters are unknown).
  std::vector<double> true_parameters;
  std::optional<double> converged_at;   ///< first time the supervisor reported convergence, s
  std::optional<double> adaptive_at;    ///< first sample the pole-placement law ran, s
  /// Samples in each identification state (IdentState order): with converged_at and
  /// adaptive_at, why mode auto never handed over (frozen for want of excitation, no response).
  std::array<std::int64_t, 6> ident_samples{};
  std::vector<IdentificationEpisode> identification;
  std::vector<FallbackEpisode> fallbacks;
  /// At the end, the order identification suggests instead (Supervisor::suggested_order): set
  /// when an order-2 fit kept designing unstable controllers.
  std::optional<int> suggested_order;
  std::vector<StepFigures> steps;
  /// The same steps on the simulator's true angle (BatchPlant::true_angle), kept only when some
  /// reading differed from it: what the motor did, beside what the sensor said.
  std::vector<StepFigures> true_angle_steps;
  double max_abs_u = 0.0;
  std::int64_t saturated_samples = 0;
  /// Samples whose PRBS was withheld at the voltage limit (Sample::prbs_withheld): identification
  /// there learns from less excitation than the settings give.
  std::int64_t prbs_withheld_samples = 0;
  std::int64_t holding_samples = 0;  ///< samples under the hold near the setpoint (pole_placement.hold_band)
  /// The friction-aware model's final Coulomb friction and offset, V; unset without the model.
  std::optional<std::array<double, 2>> final_friction;
  double final_p_trace = 0.0;
  double max_p_trace = 0.0;
  double max_abs_estimate = 0.0;
  std::string final_mode;
  std::optional<RunFault> fault;  ///< the first fault, if any; `samples` counts those completed
  int interrupted_by = 0;  ///< the signal that ended the run early (SIGINT, SIGTERM, SIGHUP), else 0

  [[nodiscard]] bool truth_known() const { return !true_parameters.empty(); }
  /// The final estimate's relative_parameter_error against the true plant is below `bound`
  /// (false when the truth is unknown).
  [[nodiscard]] bool final_relative_error_below(double bound) const;
};

/// The relative error of an estimate against the truth used for convergence times: the
/// largest |theta_i - true_i| / max(|true_i|, 1 % of the largest true value of its part).
double relative_parameter_error(const std::vector<double>& estimate, const std::vector<double>& truth, int order);

/// Runs the experiment; every sample is passed to `on_sample` if given (the CSV writer).
/// `stop_signal`, when given and not 0 before a sample, ends the run there (a signal handler
/// sets it): the plant gets its last u and then 0 V at finish, as at a normal end.
RunSummary run_experiment(const Experiment& experiment, const std::function<void(const Sample&)>& on_sample = {},
                          const std::atomic<int>* stop_signal = nullptr);

nlohmann::json to_json(const RunSummary& summary);

}  // namespace selftune
