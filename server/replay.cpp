#include "server/replay.hpp"

#include <array>
#include <charconv>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <optional>

#include "core/error.hpp"
#include "core/loop.hpp"
#include "drivers/sim/sim_motor.hpp"
#include "server/json_settings.hpp"

namespace selftune {

using nlohmann::json;

namespace {

std::vector<std::string_view> split_commas(std::string_view line) {
  std::vector<std::string_view> fields;
  std::size_t start = 0;
  while (true) {
    const std::size_t comma = line.find(',', start);
    fields.push_back(line.substr(start, comma == std::string_view::npos ? std::string_view::npos : comma - start));
    if (comma == std::string_view::npos) return fields;
    start = comma + 1;
  }
}

double parse_number(std::string_view text, const std::string& where) {
  double value = 0.0;
  const auto result = std::from_chars(text.data(), text.data() + text.size(), value);
  if (result.ec != std::errc{} || result.ptr != text.data() + text.size() || text.empty()) {
    throw InputError(where, where + ": \"" + std::string(text) + "\" is not a number");
  }
  return value;
}

/// std::getline with a bound: a file without newlines (/dev/zero) must not take all memory.
/// `complete` says whether the line ended with a newline (the last one of a log cut by a
/// crash does not).
bool read_bounded_line(std::istream& in, std::string& line, const std::string& path, std::size_t line_number,
                       bool& complete) {
  constexpr std::size_t kMaxLine = 64u << 20;  // the events line of a long experiment is the longest
  line.clear();
  complete = false;
  std::array<char, 1 << 16> chunk;
  bool extracted = false;
  for (;;) {
    in.getline(chunk.data(), chunk.size());
    const auto got = static_cast<std::size_t>(in.gcount());
    extracted = extracted || got > 0;
    if (in.eof()) {  // the last line, without a newline (or nothing)
      line.append(chunk.data(), got);
      return extracted;
    }
    if (in.fail() && got == chunk.size() - 1) {  // the chunk filled before the newline
      line.append(chunk.data(), got);
      if (line.size() > kMaxLine) {
        throw InputError("log", path + " line " + std::to_string(line_number) + " is longer than 64 MiB: not a selftune log");
      }
      in.clear();
      continue;
    }
    if (in.fail()) return false;
    line.append(chunk.data(), got - 1);  // the newline was extracted, not stored
    complete = true;
    return true;
  }
}

}  // namespace

RecordedLog read_recorded_log(const std::string& path) {
  std::error_code type_error;
  if (std::filesystem::is_directory(path, type_error)) throw InputError("log", path + " is a directory, not a log");
  std::ifstream in(path);
  if (!in) throw InputError("log", "cannot read " + path + ": " + std::strerror(errno));
  RecordedLog log;
  std::size_t settings_line = 0, plant_line = 0, events_line = 0;
  std::vector<std::string> columns;
  std::map<std::string, std::size_t> index;
  std::vector<std::size_t> theta_columns;
  std::size_t y_col = 0, u_col = 0, t_col = 0, ident_col = 0;
  std::optional<std::size_t> r_col, prbs_col, mode_col;
  std::string line;
  std::size_t line_number = 0;
  bool complete = true;
  // Each header comment once: a second one would silently win over the first.
  const auto once = [&](std::size_t& seen, std::string_view name) {
    if (seen != 0) {
      throw InputError("log", path + " line " + std::to_string(line_number) + ": a second \"" + std::string(name) +
                                  "\" line (the first is line " + std::to_string(seen) + "): not one selftune log");
    }
    seen = line_number;
  };
  while (read_bounded_line(in, line, path, line_number + 1, complete)) {
    ++line_number;
    const std::string where = path + " line " + std::to_string(line_number);
    if (line.starts_with("#")) {
      static constexpr std::string_view kSettings = "# settings: ";
      if (line.starts_with(kSettings) && columns.empty()) {
        once(settings_line, "# settings:");
        json settings;
        try {
          settings = parse_json_text(line.substr(kSettings.size()), "settings");
        } catch (const InputError& e) {
          throw InputError("log", where + ": the recorded settings are not valid JSON: " + e.what());
        }
        log.settings = parse_settings_patch(settings, LoopSettings{}, SettingsScope::experiment, "settings.");
      }
      static constexpr std::string_view kPlant = "# plant: ";
      if (line.starts_with(kPlant) && columns.empty()) {
        once(plant_line, "# plant:");
        const json plant = parse_json_text(line.substr(kPlant.size()), "plant");
        if (plant.is_object() && !plant.contains("external")) log.plant = plant;
      }
      static constexpr std::string_view kEvents = "# events: ";
      if (line.starts_with(kEvents) && columns.empty()) {
        once(events_line, "# events:");
        log.events = parse_json_text(line.substr(kEvents.size()), "events");
        if (!log.events.is_array()) throw InputError("log", where + ": the recorded events are not a JSON array");
      }
      continue;
    }
    if (columns.empty()) {
      if (settings_line == 0) throw InputError("log", path + " is not a selftune log: no \"# settings:\" line before its header");
      for (const auto field : split_commas(line)) columns.emplace_back(field);
      for (std::size_t i = 0; i < columns.size(); ++i) index[columns[i]] = i;
      for (const char* name : {"t", "y", "u", "ident"}) {
        if (!index.contains(name)) throw InputError("log", where + ": the header has no column " + name);
      }
      t_col = index["t"];
      y_col = index["y"];
      // The regressor's input: what the actuator applied, in logs that record it.
      u_col = index.contains("u_applied") ? index["u_applied"] : index["u"];
      ident_col = index["ident"];
      if (index.contains("r")) r_col = index["r"];
      if (index.contains("prbs")) prbs_col = index["prbs"];
      if (index.contains("mode")) mode_col = index["mode"];
      const int order = log.settings.estimator.order;
      for (const char part : {'a', 'b'}) {
        for (int k = 1; k <= order; ++k) {
          std::string name(1, part);  // not a + on a temporary: GCC 12 warns falsely (PR 105329)
          name += std::to_string(k);
          if (!index.contains(name)) throw InputError("log", where + ": the header has no column " + name);
          theta_columns.push_back(index[name]);
        }
      }
      continue;
    }
    try {
      const auto fields = split_commas(line);
      if (fields.size() != columns.size()) {
        throw InputError("log", where + ": " + std::to_string(fields.size()) + " fields, the header has " +
                                    std::to_string(columns.size()));
      }
      const auto number = [&](std::size_t col) { return parse_number(fields[col], where + " column " + columns[col]); };
      // One rule for every value replay uses: finite, except y nan in a row whose mode is
      // "fault", a failed reading as the loop logged it (replayed as it ran: no identification).
      const bool fault_row = mode_col && fields[*mode_col] == "fault";
      const auto finite = [&](std::size_t col, bool nan_allowed = false) {
        const double v = number(col);
        if (std::isfinite(v) || (nan_allowed && std::isnan(v))) return v;
        const std::string at = where + " column " + columns[col];
        throw InputError("log", at + ": " + std::string(fields[col]) + " is not a finite number" +
                                    (col == y_col ? " (y may be nan only in a row whose mode is \"fault\")" : ""));
      };
      const double t = finite(t_col), r = r_col ? finite(*r_col) : 0.0, y = finite(y_col, fault_row),
                   u = finite(u_col), prbs = prbs_col ? finite(*prbs_col) : 0.0;
      const double ident = number(ident_col);
      if (!(ident >= 0 && ident <= 5 && ident == std::floor(ident))) {
        throw InputError("log", where + " column ident: " + std::string(fields[ident_col]) + " is not 0, 1, 2, 3, 4 or 5");
      }
      std::array<double, 6> theta{};
      for (std::size_t k = 0; k < theta_columns.size(); ++k) theta[k] = number(theta_columns[k]);
      log.t.push_back(t);
      log.r.push_back(r);
      log.y.push_back(y);
      log.u.push_back(u);
      log.prbs.push_back(prbs);
      log.identified.push_back(ident != 0);
      log.held_saturated.push_back(ident == 5);
      log.theta.insert(log.theta.end(), theta.begin(), theta.begin() + static_cast<std::ptrdiff_t>(theta_columns.size()));
      if (std::isnan(y)) ++log.fault_samples;
    } catch (const InputError& e) {
      // A log cut by a crash, a kill or a copy in progress ends in part of a row: the whole
      // rows are replayed. Only the last line may be cut; it has no newline.
      if (complete) throw;
      log.warnings.push_back(std::string(e.what()) + ": the last line has no newline, the log was cut in the "
                                                     "middle of a row; the whole rows before it are replayed");
    }
  }
  if (columns.empty()) throw InputError("log", path + " is not a selftune log: no header");
  if (log.y.empty()) throw InputError("log", path + " has no samples");
  return log;
}

double fit_percent(const std::vector<double>& y, const std::vector<double>& yhat) {
  double mean = 0.0;
  for (const double v : y) mean += v;
  mean /= static_cast<double>(y.size());
  double error = 0.0, spread = 0.0;
  for (std::size_t i = 0; i < y.size(); ++i) {
    error += (y[i] - yhat[i]) * (y[i] - yhat[i]);
    spread += (y[i] - mean) * (y[i] - mean);
  }
  return 100.0 * (1.0 - std::sqrt(error) / std::sqrt(spread));
}

ReplayResult replay_log(const RecordedLog& log, const json& settings_patch,
                        const std::function<void(const Sample&)>& on_sample) {
  ReplayResult result;
  result.settings = settings_patch.empty()
                        ? log.settings
                        : parse_settings_patch(settings_patch, log.settings, SettingsScope::experiment);
  if (result.settings.sample_time != log.settings.sample_time) {
    throw InputError("sample_time", "sample_time is the log's (" + detail::format_value(log.settings.sample_time) +
                                        " s): a replay cannot change it");
  }
  const int order = result.settings.estimator.order;
  const bool same_order = order == log.settings.estimator.order;
  const int logged_order = log.settings.estimator.order;
  AnyLoop loop(result.settings);
  const double Ts = result.settings.sample_time;
  LoopSettings running = result.settings;
  // The run's plant, so that its plant events parse as they did; the plant itself is the log.
  SimPlantSettings plant = log.plant.is_object() ? parse_plant_patch(log.plant, SimPlantSettings{}, "log plant.")
                                                 : SimPlantSettings{};
  std::size_t next_event = 0;
  for (std::size_t n = 0; n < log.y.size(); ++n) {
    // As the runner does: each event before the first sample at or after its time.
    const double t = static_cast<double>(n) * Ts;
    while (next_event < log.events.size()) {
      const json& event = log.events[next_event];
      const std::string field = "events[" + std::to_string(next_event) + "]";
      if (!event.is_object() || !event.contains("t") || !event["t"].is_number()) {
        throw InputError("log", "the log's " + field + " has no time t");
      }
      if (event["t"].get<double>() > t + 1e-9 * Ts) break;
      json body = event;
      body.erase("t");
      const bool clear_fault_only = body.erase("clear_fault") > 0 && body.empty();  // the log's u holds its effect
      ++next_event;
      if (clear_fault_only) continue;
      const ParsedCommand command = parse_command(body, running, &plant, SettingsScope::live, "log " + field + ".");
      loop.apply(command.loop);
      running = command.loop.settings;
      if (command.plant) plant = *command.plant;
    }
    Sample s = loop.replay(log.y[n], log.u[n], log.identified[n], log.r[n], log.prbs[n], log.held_saturated[n]);
    s.t = log.t[n];
    s.r = log.r[n];
    if (s.ident == IdentState::updating) ++result.identified_samples;
    if (same_order) {
      const double* logged = &log.theta[n * 2 * logged_order];
      for (int k = 0; k < 2 * order; ++k) {
        result.max_difference_from_log = std::max(result.max_difference_from_log, std::abs(s.theta[k] - logged[k]));
      }
    }
    if (n + 1 == log.y.size()) {
      result.final_estimates.assign(s.theta.begin(), s.theta.begin() + 2 * order);
      result.final_estimates_std.assign(s.theta_std.begin(), s.theta_std.begin() + 2 * order);
    }
    if (on_sample) on_sample(s);
    ++result.samples;
  }
  if (same_order) result.logged_final_estimates.assign(log.theta.end() - 2 * logged_order, log.theta.end());

  // The final model against the whole log: one step ahead from the measured past, and simulated
  // from the recorded input alone (started from the first N measured outputs). A fault row's y
  // (nan) is left out: no prediction uses it and none is compared with it.
  const auto a = [&](int k) { return result.final_estimates[k - 1]; };
  const auto b = [&](int k) { return result.final_estimates[order + k - 1]; };
  const std::size_t size = log.y.size();
  const auto known = [&](std::size_t n) { return std::isfinite(log.y[n]); };
  // The simulation starts from the first N consecutive measured outputs.
  std::size_t start = 0;
  for (std::size_t run = 0; start + run < size && run < static_cast<std::size_t>(order);) {
    if (known(start + run)) {
      ++run;
    } else {
      start += run + 1;
      run = 0;
    }
  }
  std::vector<double> measured, one_step, simulated_measured, simulated_compared;
  std::vector<double> simulated(log.y.begin(), log.y.begin() + static_cast<std::ptrdiff_t>(std::min(size, start + order)));
  for (std::size_t n = order; n < size; ++n) {
    bool past_known = known(n);
    double predicted = 0.0, free_run = 0.0;
    for (int k = 1; k <= order; ++k) {
      predicted += -a(k) * log.y[n - k] + b(k) * log.u[n - k];
      past_known = past_known && known(n - k);
      if (n >= start + order) free_run += -a(k) * simulated[n - k] + b(k) * log.u[n - k];
    }
    if (past_known) {
      measured.push_back(log.y[n]);
      one_step.push_back(predicted);
    }
    if (n < start + order) continue;
    simulated.push_back(free_run);
    if (known(n)) {
      simulated_measured.push_back(log.y[n]);
      simulated_compared.push_back(free_run);
    }
  }
  result.fault_samples = log.fault_samples;
  result.one_step_fit_percent = measured.empty() ? NAN : fit_percent(measured, one_step);
  result.simulated_fit_percent = simulated_measured.empty() ? NAN : fit_percent(simulated_measured, simulated_compared);
  if (!std::isfinite(result.one_step_fit_percent) || !std::isfinite(result.simulated_fit_percent)) {
    if (measured.empty() && log.fault_samples > 0) {
      result.fit_note = "no fit: no " + std::to_string(order + 1) +
                        " consecutive samples with a measured y (the log's fault rows have none)";
    } else if (measured.empty()) {
      result.fit_note = "no fit: the log has fewer than " + std::to_string(order + 1) + " samples";
    } else {
      result.fit_note = "no fit: the measured y does not vary, or the model's output is not finite";
    }
  }
  return result;
}

json to_json(const ReplayResult& r) {
  const int order = r.settings.estimator.order;
  const auto named = [order](const std::vector<double>& theta) {
    if (theta.empty()) return json(nullptr);
    json out = json::object();
    for (int k = 0; k < order; ++k) {
      std::string a = "a", b = "b";
      a += std::to_string(k + 1);
      b += std::to_string(k + 1);
      out[a] = std::isfinite(theta[k]) ? json(theta[k]) : json(nullptr);
      out[b] = std::isfinite(theta[order + k]) ? json(theta[order + k]) : json(nullptr);
    }
    return out;
  };
  const auto number = [](double v) { return std::isfinite(v) ? json(v) : json(nullptr); };
  json out = {{"samples", r.samples},
          {"identified_samples", r.identified_samples},
          {"estimator", to_json(r.settings)["estimator"]},
          {"final_estimates", named(r.final_estimates)},
          {"final_estimates_std", named(r.final_estimates_std)},
          {"logged_final_estimates", named(r.logged_final_estimates)},
          {"max_difference_from_log", r.logged_final_estimates.empty() ? json(nullptr) : json(r.max_difference_from_log)},
          {"fit_percent", {{"one_step", number(r.one_step_fit_percent)}, {"simulated", number(r.simulated_fit_percent)}}}};
  if (r.fault_samples > 0) out["fault_samples"] = r.fault_samples;  // y nan: left out of the fit
  if (!r.fit_note.empty()) out["fit_note"] = r.fit_note;
  return out;
}

}  // namespace selftune
