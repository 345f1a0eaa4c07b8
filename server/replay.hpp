#pragma once
// `selftune replay LOG.csv`: identification re-run offline over a recorded log's y and u, with
// the log's estimator settings or others, and the fit of the resulting model to the log.

#include <nlohmann/json.hpp>

#include <cmath>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "core/sample.hpp"
#include "core/settings.hpp"

namespace selftune {

/// The columns of a selftune CSV log that replay needs, and the settings it recorded.
struct RecordedLog {
  LoopSettings settings;  ///< from the "# settings:" comment: the settings at the first sample
  /// From "# events:" (logs of `selftune run`): the schedule of commands, each with its time t.
  /// A server run's log has none: changes made while it ran are not recorded.
  nlohmann::json events = nlohmann::json::array();
  std::vector<double> t, r, y, u;  ///< r is 0 where the log has no r column
  std::vector<double> prbs;        ///< the PRBS part of u (iv's instrument); 0 without the column
  std::vector<bool> identified;  ///< ident column not 0 (off)
  /// ident column 5: the loop held the update for an input at its limit it could not confirm
  std::vector<bool> held_saturated;
  std::vector<double> theta;     ///< the logged estimates, [a1..aN, b1..bN] row after row
  /// From "# plant:": the simulator's settings the run started with (null for an external plant).
  nlohmann::json plant;
  /// Rows whose y is nan: the loop's fault rows (mode "fault"), the only place a non-finite
  /// value is accepted.
  std::int64_t fault_samples = 0;
  /// For stderr: a last line cut in the middle of a row (a crash), which is not replayed.
  std::vector<std::string> warnings;
};

/// Reads a log written by `selftune run --csv` or a server run. Throws InputError naming the
/// line and column for anything else (not a selftune log, a malformed or short row, a number
/// that does not parse, a value replay uses that is not finite, except y nan in a fault row, a
/// second "# settings:" line). Only a last line with no newline may be malformed: a log cut in
/// the middle of a row; it is left out, with a warning in `warnings`.
RecordedLog read_recorded_log(const std::string& path);

/// Model fit in percent, as MATLAB's compare reports it: 100 (1 - |y - yhat| / |y - mean(y)|).
double fit_percent(const std::vector<double>& y, const std::vector<double>& yhat);

struct ReplayResult {
  LoopSettings settings;
  std::int64_t samples = 0;
  int identified_samples = 0;
  std::vector<double> final_estimates;  ///< [a1..aN, b1..bN]
  std::vector<double> final_estimates_std;  ///< their standard deviations, NaN if never updated
  std::vector<double> logged_final_estimates;
  double max_difference_from_log = 0.0;  ///< largest difference of any estimate at any sample
  double one_step_fit_percent = NAN;     ///< one-step-ahead prediction with the final estimates
  double simulated_fit_percent = NAN;    ///< the model simulated from u alone
  std::int64_t fault_samples = 0;        ///< samples with y nan (fault rows), left out of the fit
  std::string fit_note;                  ///< why a fit is null, empty when both are numbers
};

/// Replays `log` with its own settings patched by `settings_patch` (a settings object as in a
/// --config file; empty: the log's own), applying the log's events at their times as the run
/// did (their plant changes aside: the plant is the log). Throws InputError for a patch that is
/// not valid.
/// `on_sample` sees every replayed sample (for --csv); none is kept, so an hour at 1 kHz fits.
ReplayResult replay_log(const RecordedLog& log, const nlohmann::json& settings_patch,
                        const std::function<void(const Sample&)>& on_sample = {});

nlohmann::json to_json(const ReplayResult& result);

}  // namespace selftune
