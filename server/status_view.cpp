#include "server/status_view.hpp"

#include <cmath>
#include <cstring>
#include <sstream>

#include "core/motor.hpp"
#include "core/polynomial.hpp"
#include "drivers/external/external_driver.hpp"

namespace selftune {

using nlohmann::json;

void StatusView::update(const std::vector<LoopRecord>& records) {
  std::lock_guard lock(mutex_);
  for (const auto& r : records) {
    jitter_.add(r.wake_latency_ns);
    compute_.add(r.compute_ns);
    overruns_total_ += r.missed_deadlines;
    if (r.missed_deadlines > 0) ++late_samples_total_;
    if (!r.sample.converged) {
      converged_since_t_ = NAN;
    } else if (std::isnan(converged_since_t_)) {
      converged_since_t_ = r.sample.t;
    }
  }
  records_total_ += static_cast<std::int64_t>(records.size());
  latest_ = records.back();
}

LoopSnapshot StatusView::snapshot() const {
  std::lock_guard lock(mutex_);
  LoopSnapshot s;
  s.latest = latest_;
  s.records_total = records_total_;
  s.overruns_total = overruns_total_;
  s.late_samples_total = late_samples_total_;
  s.jitter_p50_s = jitter_.quantile_s(0.5);
  s.jitter_p99_s = jitter_.quantile_s(0.99);
  s.jitter_max_s = jitter_.max_s();
  s.jitter_sum_s = jitter_.sum_s();
  s.jitter_count = jitter_.count();
  s.compute_p50_s = compute_.quantile_s(0.5);
  s.compute_p99_s = compute_.quantile_s(0.99);
  s.compute_max_s = compute_.max_s();
  s.compute_sum_s = compute_.sum_s();
  s.compute_count = compute_.count();
  s.converged_since_t = converged_since_t_;
  return s;
}

std::optional<LoopRecord> StatusView::latest() const {
  std::lock_guard lock(mutex_);
  return latest_;
}

namespace {

json complex_list(const std::vector<std::complex<double>>& zs) {
  json out = json::array();
  for (const auto& z : zs) out.push_back({z.real(), z.imag()});
  return out;
}

std::string param_name(char part, int k) {
  std::string name(1, part);
  name += std::to_string(k + 1);
  return name;
}

/// Plant poles and zeros of the estimate, the desired and the actual closed-loop poles.
json poles_json(const Sample& s, const LoopSettings& settings) {
  const int N = s.order;
  std::vector<double> A = {1.0}, B = {0.0}, F = {1.0}, G;
  for (int k = 0; k < N; ++k) {
    A.push_back(s.theta[k]);
    B.push_back(s.theta[N + k]);
  }
  for (int k = 0; k < N - 1; ++k) F.push_back(s.alpha[k]);
  for (int k = 0; k <= N; ++k) G.push_back(s.beta[k]);
  const auto d = desired_polynomial(settings.pole_placement.zeta, settings.pole_placement.wn, settings.sample_time);
  json out;
  bool finite = true;
  for (double v : A) finite = finite && std::isfinite(v);
  for (double v : B) finite = finite && std::isfinite(v);
  out["plant_poles"] = finite ? complex_list(poly_roots_z(A)) : json::array();
  // B = z^-1 (b1 + b2 z^-1 + ..): its zeros are those of b1 + b2 z^-1 + ...
  std::vector<double> b_tail(B.begin() + 1, B.end());
  out["plant_zeros"] = (finite && b_tail[0] != 0.0) ? complex_list(poly_roots_z(b_tail)) : json::array();
  out["desired_poles"] = complex_list(poly_roots_z({1.0, d[0], d[1]}));
  // The other 2N - 2 closed-loop poles: all at pole_placement.observer_pole.
  out["observer_poles"] = json::array();
  for (int k = 0; k < 2 * N - 2; ++k) out["observer_poles"].push_back({settings.pole_placement.observer_pole, 0.0});
  const auto characteristic = poly_add(poly_multiply(poly_multiply(A, {1.0, -1.0}), F), poly_multiply(B, G));
  bool controller_finite = true;
  for (double v : characteristic) controller_finite = controller_finite && std::isfinite(v);
  out["closed_loop_poles"] =
      (finite && controller_finite && s.beta[0] != 0.0) ? complex_list(poly_roots_z(characteristic)) : json::array();
  return out;
}

double wall_ms(const LoopRecord& r, std::int64_t monotonic_to_wall_ns) {
  return static_cast<double>(r.monotonic_ns + monotonic_to_wall_ns) * 1e-6;
}

}  // namespace

json fault_json(const LoopRecord& r) {
  json out = {{"reason", to_string(r.fault)}, {"io", to_string(r.io)}};
  if (r.io_errno != 0) {
    const char* name = strerrorname_np(r.io_errno);
    out["errno"] = name ? name : std::to_string(r.io_errno);
    out["detail"] = std::strerror(r.io_errno);
  }
  if (r.plant_exit_status >= 0) out["plant_exit"] = "the external plant " + describe_wait_status(r.plant_exit_status);
  return out;
}

json json_number(double v) { return std::isfinite(v) ? json(v) : json(nullptr); }

json sample_json(const Sample& s) {
  const int N = s.order;
  json theta = json::object(), theta_std = json::object(), controller = json::object();
  for (int k = 0; k < N; ++k) {
    theta[param_name('a', k)] = json_number(s.theta[k]);
    theta[param_name('b', k)] = json_number(s.theta[N + k]);
    theta_std[param_name('a', k)] = json_number(s.theta_std[k]);
    theta_std[param_name('b', k)] = json_number(s.theta_std[N + k]);
  }
  for (int k = 0; k <= N; ++k) controller["beta" + std::to_string(k)] = json_number(s.beta[k]);
  controller["alpha"] = json_number(s.alpha[0]);
  if (N == 3) controller["alpha2"] = json_number(s.alpha[1]);
  controller["T"] = json_number(s.T);
  return {{"n", s.n},
          {"t", s.t},
          {"r", s.r},
          {"y", json_number(s.y)},
          {"u", s.u},
          {"u_c", json_number(s.u_c)},
          {"prbs", s.prbs},
          {"e", json_number(s.e)},
          {"estimates", theta},
          {"estimates_std", theta_std},
          {"controller", controller},
          {"p_trace", json_number(s.p_trace)},
          {"excitation", json_number(s.excitation)},
          {"excitation_floor", json_number(s.excitation_floor)},
          {"prbs_amplitude", json_number(s.prbs_amplitude)},
          {"prbs_correlation", json_number(s.prbs_correlation)},
          {"friction", json_number(s.friction)},
          {"offset", json_number(s.offset)},
          {"u_friction", json_number(s.u_friction)},
          {"holding", s.holding},
          {"rcond", json_number(s.rcond)}};
}

json true_parameters(const SimPlantSettings& plant, double Ts, int order) {
  const DiscreteModel m = zoh_transfer_function(plant.motor, Ts);
  json out = json::object();
  for (int k = 0; k < order; ++k) {
    out[param_name('a', k)] = m.den[k + 1];
    out[param_name('b', k)] = m.num[k + 1];
  }
  return out;
}

json state_json(const StateInputs& in) {
  const ServerFacts& facts = *in.facts;
  const LoopSettings& settings = in.settings.settings;
  const LoopSnapshot& loop = in.loop;
  json out;
  out["settings"] = to_json(settings);
  out["stopped"] = in.settings.stopped
                       ? json{{"by", in.settings.stopped->by}, {"at", in.settings.stopped->at}}
                       : json(nullptr);
  out["run"] = in.active_run;
  out["driver"] = {{"name", facts.driver_name}, {"description", facts.driver_description}};
  out["server"] = facts.instance;
  out["storage"] = in.storage;
  out["commissioning"] = in.commissioning;
  out["loop"] = {{"period_s", facts.period_s},
                 {"samples", loop.records_total},
                 {"overruns", loop.overruns_total},
                 {"late_samples", loop.late_samples_total},
                 {"dropped_records", in.dropped_records},
                 {"jitter_p50_s", loop.jitter_p50_s},
                 {"jitter_p99_s", loop.jitter_p99_s},
                 {"jitter_max_s", loop.jitter_max_s},
                 {"compute_p50_s", loop.compute_p50_s},
                 {"compute_max_s", loop.compute_max_s},
                 {"sched_fifo", facts.sched_fifo},
                 {"memory_locked", facts.memory_locked},
                 {"cpu", facts.rt_cpu >= 0 ? json(facts.rt_cpu) : json(nullptr)},
                 {"running", in.loop_running}};
  out["stream_clients"] = in.stream_clients;
  if (in.settings.plant) {
    out["true_parameters"] = true_parameters(*in.settings.plant, facts.period_s, settings.estimator.order);
  }
  if (!loop.latest) {
    out["sample"] = nullptr;
    out["status"] = {{"health", "starting"}};
    return out;
  }
  const LoopRecord& r = *loop.latest;
  const Sample& s = r.sample;
  out["sample"] = sample_json(s);
  out["sample"]["wall_ms"] = wall_ms(r, facts.monotonic_to_wall_ns);
  out["status"] = {{"mode", to_string(s.mode)},
                   {"active", to_string(s.active)},
                   {"form", to_string(settings.pole_placement.form)},
                   {"identification", to_string(s.ident)},
                   {"converged", s.converged},
                   {"converged_since", json_number(loop.converged_since_t)},
                   {"estimate_valid", s.estimate_valid},
                   {"design", to_string(s.design)},
                   {"fallback", to_string(s.fallback)},
                   {"reidentifying", s.reidentifying},
                   {"fallback_final", s.fallback_final},
                   {"robustness", json_number(s.robustness)},
                   {"suggested_order", s.suggested_order != 0 ? json(s.suggested_order) : json(nullptr)},
                   {"saturated", s.saturated},
                   {"prbs_withheld", s.prbs_withheld},
                   {"p_trace", json_number(s.p_trace)},
                   {"excitation", json_number(s.excitation)},
                   {"health", to_string(r.health)},
                   {"fault", r.health == LoopHealth::fault ? fault_json(r) : json(nullptr)}};
  out["poles"] = poles_json(s, settings);
  out["applied_seq"] = r.applied_seq;
  return out;
}

std::vector<std::string> stream_column_names(int order) {
  std::vector<std::string> names = {"t", "r", "y", "u", "u_c", "prbs", "e", "p_trace", "excitation"};
  for (int k = 0; k < order; ++k) names.push_back(param_name('a', k));
  for (int k = 0; k < order; ++k) names.push_back(param_name('b', k));
  for (int k = 0; k < order; ++k) names.push_back(param_name('a', k) + "_std");
  for (int k = 0; k < order; ++k) names.push_back(param_name('b', k) + "_std");
  for (int k = 0; k <= order; ++k) names.push_back("beta" + std::to_string(k));
  names.emplace_back("alpha");
  if (order == 3) names.emplace_back("alpha2");
  names.emplace_back("wall_ms");
  names.emplace_back("ident");
  return names;
}

void stream_row(const LoopRecord& r, int order, std::int64_t monotonic_to_wall_ns, double* out) {
  const Sample& s = r.sample;
  const int N = order;
  for (double v : {s.t, s.r, s.y, s.u, s.u_c, s.prbs, s.e, s.p_trace, s.excitation}) *out++ = v;
  for (int k = 0; k < 2 * N; ++k) *out++ = s.theta[k];
  for (int k = 0; k < 2 * N; ++k) *out++ = s.theta_std[k];
  for (int k = 0; k <= N; ++k) *out++ = s.beta[k];
  for (int k = 0; k < N - 1; ++k) *out++ = s.alpha[k];
  *out++ = wall_ms(r, monotonic_to_wall_ns);
  *out = static_cast<double>(static_cast<int>(s.ident));
}

json stream_value(const std::string& column, double v) {
  if (column == "ident" && std::isfinite(v)) return static_cast<int>(v);
  return json_number(v);
}

std::string samples_json(const std::vector<LoopRecord>& records, std::int64_t monotonic_to_wall_ns,
                         const std::string& server) {
  // Columns of numbers, so a browser appends them directly.
  const int order = records.front().sample.order;
  const std::vector<std::string> names = stream_column_names(order);
  std::vector<json> columns(names.size(), json::array());
  std::vector<double> row(names.size());
  for (const auto& r : records) {
    stream_row(r, order, monotonic_to_wall_ns, row.data());
    for (std::size_t c = 0; c < names.size(); ++c) columns[c].push_back(stream_value(names[c], row[c]));
  }
  json out;
  for (std::size_t c = 0; c < names.size(); ++c) out[names[c]] = std::move(columns[c]);
  const LoopRecord& last = records.back();
  out["n0"] = records.front().sample.n;
  out["server"] = server;
  out["count"] = records.size();
  out["mode"] = to_string(last.sample.mode);
  out["active"] = to_string(last.sample.active);
  out["health"] = to_string(last.health);
  return out.dump();
}

std::string status_signature(const LoopRecord& last) {
  std::ostringstream status;
  status << to_string(last.sample.mode) << to_string(last.sample.active) << to_string(last.health)
         << to_string(last.fault) << last.sample.converged << last.sample.estimate_valid
         << static_cast<int>(last.sample.ident) << ' ' << last.applied_seq << ' '
         << to_string(last.commissioning.verdict);
  return status.str();
}

std::string metrics_text(const MetricsInputs& in) {
  const LoopSnapshot& l = in.loop;
  std::ostringstream out;
  out.precision(9);
  auto metric = [&out](const char* name, const char* type, const char* help) {
    out << "# HELP " << name << " " << help << "\n# TYPE " << name << " " << type << "\n";
  };
  metric("selftune_loop_period_seconds", "gauge", "Configured sample period.");
  out << "selftune_loop_period_seconds " << in.period_s << "\n";
  metric("selftune_loop_jitter_seconds", "summary", "Wake-up latency after each deadline.");
  out << "selftune_loop_jitter_seconds{quantile=\"0.5\"} " << l.jitter_p50_s << "\n"
      << "selftune_loop_jitter_seconds{quantile=\"0.99\"} " << l.jitter_p99_s << "\n"
      << "selftune_loop_jitter_seconds{quantile=\"1\"} " << l.jitter_max_s << "\n"
      << "selftune_loop_jitter_seconds_sum " << l.jitter_sum_s << "\n"
      << "selftune_loop_jitter_seconds_count " << l.jitter_count << "\n";
  metric("selftune_loop_jitter_max_seconds", "gauge", "Largest wake-up latency.");
  out << "selftune_loop_jitter_max_seconds " << l.jitter_max_s << "\n";
  metric("selftune_loop_overruns_total", "counter", "Deadlines missed.");
  out << "selftune_loop_overruns_total " << l.overruns_total << "\n";
  metric("selftune_loop_late_samples_total", "counter",
         "Samples that missed one deadline or more (one stall, however long).");
  out << "selftune_loop_late_samples_total " << l.late_samples_total << "\n";
  metric("selftune_loop_compute_seconds", "summary", "Time from wake-up to the output written.");
  out << "selftune_loop_compute_seconds{quantile=\"0.5\"} " << l.compute_p50_s << "\n"
      << "selftune_loop_compute_seconds{quantile=\"0.99\"} " << l.compute_p99_s << "\n"
      << "selftune_loop_compute_seconds{quantile=\"1\"} " << l.compute_max_s << "\n"
      << "selftune_loop_compute_seconds_sum " << l.compute_sum_s << "\n"
      << "selftune_loop_compute_seconds_count " << l.compute_count << "\n";
  metric("selftune_stream_clients", "gauge", "Connected stream clients.");
  out << "selftune_stream_clients " << in.stream_clients << "\n";
  metric("selftune_stream_clients_dropped_total", "counter", "Stream clients dropped for not keeping up.");
  out << "selftune_stream_clients_dropped_total " << in.stream_clients_dropped << "\n";
  metric("selftune_samples_total", "counter", "Samples the loop has produced.");
  out << "selftune_samples_total " << l.records_total << "\n";
  metric("selftune_records_dropped_total", "counter", "Samples lost between the loop and the publisher.");
  out << "selftune_records_dropped_total " << in.dropped_records << "\n";
  metric("selftune_publisher_errors_total", "counter", "Unexpected errors caught in the publisher thread.");
  out << "selftune_publisher_errors_total " << in.publisher_errors << "\n";
  metric("selftune_http_connections", "gauge", "Open HTTP connections.");
  out << "selftune_http_connections " << in.http_connections << "\n";
  metric("selftune_http_connections_evicted_total", "counter",
         "Idle or incomplete connections closed to make room at the connection cap.");
  out << "selftune_http_connections_evicted_total " << in.http_connections_evicted << "\n";
  metric("selftune_loop_fault", "gauge", "1 while the loop is in the fault state.");
  out << "selftune_loop_fault " << ((l.latest && l.latest->health == LoopHealth::fault) ? 1 : 0) << "\n";
  return out.str();
}

}  // namespace selftune
