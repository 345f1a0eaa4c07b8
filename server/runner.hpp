#pragma once
// The headless experiment runner: the same SelfTuningLoop on virtual time with the simulator
// or an external plant (server/batch_plant.hpp), as fast as the CPU allows, with a JSON
// summary of what happened.

#include <nlohmann/json.hpp>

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

/// A plant that failed to answer: the run ends there.
struct RunFault {
  double t = 0.0;            ///< s, the sample that failed
  std::int64_t sample = 0;
  std::string reason;        ///< "sensor_read" or "actuator_write", as the server names them
  std::string detail;        ///< what the plant did ("... printed \"abc\": not a number")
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
  std::vector<IdentificationEpisode> identification;
  std::vector<StepFigures> steps;
  double max_abs_u = 0.0;
  std::int64_t saturated_samples = 0;
  double final_p_trace = 0.0;
  double max_p_trace = 0.0;
  double max_abs_estimate = 0.0;
  std::string final_mode;
  std::optional<RunFault> fault;  ///< set when the plant failed; `samples` counts those completed

  [[nodiscard]] bool truth_known() const { return !true_parameters.empty(); }
  /// The final estimate's relative_parameter_error against the true plant is below `bound`
  /// (false when the truth is unknown).
  [[nodiscard]] bool final_relative_error_below(double bound) const;
};

/// The relative error of an estimate against the truth used for convergence times: the
/// largest |theta_i - true_i| / max(|true_i|, 1 % of the largest true value of its part).
double relative_parameter_error(const std::vector<double>& estimate, const std::vector<double>& truth, int order);

/// Runs the experiment; every sample is passed to `on_sample` if given (the CSV writer).
RunSummary run_experiment(const Experiment& experiment, const std::function<void(const Sample&)>& on_sample = {});

nlohmann::json to_json(const RunSummary& summary);

}  // namespace selftune
