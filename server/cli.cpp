#include "server/cli.hpp"

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <sched.h>
#include <signal.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <memory>
#include <random>
#include <sstream>

#include "core/motor.hpp"
#include "core/polynomial.hpp"
#include "core/pole_placement.hpp"
#include "core/supervisor.hpp"
#include "server/csv_log.hpp"
#include "server/external_plant_settings.hpp"
#include "server/experiment.hpp"
#include "server/replay.hpp"
#include "server/runner.hpp"
#include "server/serve.hpp"

namespace selftune {

using nlohmann::json;

namespace {

json complex_pair(const std::complex<double>& z) { return json::array({z.real(), z.imag()}); }

int run_model(const MotorParams& motor, double Ts, bool as_json) {
  if (auto error = motor.validate()) {
    std::cerr << "selftune model: " << error->message << "\n";
    return kExitBadInput;
  }
  if (!(std::isfinite(Ts) && Ts > 0 && Ts <= 100)) {
    std::cerr << "selftune model: Ts " << Ts << " must be in (0, 100] s\n";
    return kExitBadInput;
  }
  const DiscreteModel m = zoh_transfer_function(motor, Ts);
  if (as_json) {
    json out = {{"Ts", Ts}, {"num", m.num}, {"den", m.den}};
    out["continuous_poles"] = json::array();
    out["discrete_poles"] = json::array();
    for (const auto& p : m.continuous_poles) out["continuous_poles"].push_back(complex_pair(p));
    for (const auto& p : m.discrete_poles) out["discrete_poles"].push_back(complex_pair(p));
    std::cout << out.dump(2) << "\n";
  } else {
    std::cout.precision(10);
    std::cout << "ZOH model at Ts = " << Ts << " s:\n"
              << "  num: b1 = " << m.num[1] << ", b2 = " << m.num[2] << ", b3 = " << m.num[3] << "\n"
              << "  den: a1 = " << m.den[1] << ", a2 = " << m.den[2] << ", a3 = " << m.den[3] << "\n"
              << "  continuous poles (rad/s):";
    for (const auto& p : m.continuous_poles) std::cout << " " << p;
    std::cout << "\n  discrete poles:";
    for (const auto& p : m.discrete_poles) std::cout << " " << p;
    std::cout << "\n";
  }
  return kExitOk;
}

std::vector<double> parse_number_list(const std::string& text, const std::string& field) {
  std::vector<double> values;
  std::stringstream in(text);
  std::string item;
  while (std::getline(in, item, ',')) {
    std::size_t used = 0;
    double v = 0.0;
    try {
      v = std::stod(item, &used);
    } catch (const std::exception&) {
      throw InputError(field, field + ": \"" + item + "\" is not a number");
    }
    if (used != item.size() || !std::isfinite(v)) throw InputError(field, field + ": \"" + item + "\" is not a finite number");
    values.push_back(v);
  }
  return values;
}

template <int N>
json design_json(const std::vector<double>& model, const std::array<double, 2>& d, double min_rcond,
                 double observer_pole) {
  std::array<double, N> a, b;
  for (int k = 0; k < N; ++k) {
    a[k] = model[k];
    b[k] = model[N + k];
  }
  const DesignResult<N> r = design_pole_placement<N>(a, b, d, min_rcond, observer_pole);
  json out;
  for (int k = 0; k <= N; ++k) out["beta" + std::to_string(k)] = r.controller.beta[k];
  out["alpha"] = r.controller.alpha[0];
  if (N == 3) out["alpha2"] = r.controller.alpha[N - 2];
  out["T"] = r.controller.T;
  out["t"] = r.controller.t;
  out["d"] = {1.0, d[0], d[1]};
  out["observer_pole"] = observer_pole;
  out["rcond"] = r.rcond;
  out["ok"] = r.ok;
  out["closed_loop_poles"] = nullptr;
  out["nyquist_gain"] = nullptr;
  out["controller_poles"] = nullptr;
  out["controller_stable"] = nullptr;
  if (!r.ok) return out;  // no controller: nothing to put in a loop
  // The controller's own poles other than its integrator, the roots of F: the supervisor
  // refuses a design with one outside kMaxControllerPole (unstable_controller).
  std::vector<double> f_poly = {1.0};
  for (int k = 0; k < N - 1; ++k) f_poly.push_back(r.controller.alpha[k]);
  out["controller_poles"] = json::array();
  bool stable = true;
  for (const auto& p : poly_roots_z(f_poly)) {
    out["controller_poles"].push_back(complex_pair(p));
    stable = stable && std::abs(p) < Supervisor<N>::kMaxControllerPole;
  }
  out["controller_stable"] = stable;
  // The closed loop actually obtained: roots of A (1 - z^-1) F + B G.
  std::vector<double> A = {1.0}, B = {0.0}, F = {1.0}, G;
  for (int k = 0; k < N; ++k) {
    A.push_back(a[k]);
    B.push_back(b[k]);
  }
  for (int k = 0; k < N - 1; ++k) F.push_back(r.controller.alpha[k]);
  for (int k = 0; k <= N; ++k) G.push_back(r.controller.beta[k]);
  const auto characteristic = poly_add(poly_multiply(poly_multiply(A, {1.0, -1.0}), F), poly_multiply(B, G));
  out["closed_loop_poles"] = json::array();
  for (const auto& p : poly_roots_z(characteristic)) out["closed_loop_poles"].push_back(complex_pair(p));
  // The controller's gain from y to u at the Nyquist frequency (z = -1), V per rad: what it
  // puts on the motor per radian of sample-to-sample sensor noise.
  double g = 0.0, f = 0.0;
  for (int k = 0; k <= N; ++k) g += (k % 2 ? -1.0 : 1.0) * G[static_cast<std::size_t>(k)];
  for (int k = 0; k < N; ++k) f += (k % 2 ? -1.0 : 1.0) * F[static_cast<std::size_t>(k)];
  out["nyquist_gain"] = std::abs(g / (2.0 * f));
  return out;
}

int run_design(const std::string& model_text, double zeta, double wn, double Ts, double observer_pole, bool as_json) {
  const std::vector<double> model = parse_number_list(model_text, "--model");
  if (model.size() != 4 && model.size() != 6) {
    throw InputError("--model", "--model needs a1,a2,b1,b2 (order 2) or a1,a2,a3,b1,b2,b3 (order 3), got " +
                                    std::to_string(model.size()) + " values");
  }
  if (!(std::isfinite(Ts) && Ts > 0 && Ts <= 10)) throw InputError("--Ts", "--Ts must be in (0, 10] s");
  PolePlacementConfig config;
  config.zeta = zeta;
  config.wn = wn;
  config.observer_pole = observer_pole;
  if (auto error = config.validate(Ts, "--")) {
    // The flag is spelt with a hyphen.
    for (std::string* text : {&error->field, &error->message}) {
      if (const auto at = text->find("--observer_pole"); at != std::string::npos) text->replace(at, 15, "--observer-pole");
    }
    throw InputError(error->field, error->message);
  }
  const auto d = desired_polynomial(zeta, wn, Ts);
  const json out = model.size() == 4 ? design_json<2>(model, d, config.min_rcond, observer_pole)
                                     : design_json<3>(model, d, config.min_rcond, observer_pole);
  if (as_json) {
    std::cout << out.dump(2) << "\n";
  } else {
    std::cout.precision(10);
    for (const auto& [key, value] : out.items()) std::cout << key << " = " << value.dump() << "\n";
  }
  if (!out["ok"].get<bool>()) {
    std::cout.flush();  // the design first, then why it is no good
    std::cerr << "selftune design: the model is ill-conditioned for pole placement (rcond "
              << out["rcond"].get<double>() << "): a pole-zero cancellation or b = 0\n";
    return kExitBadInput;
  }
  if (!out["controller_stable"].get<bool>()) {
    std::cout.flush();
    std::cerr << "selftune design: the controller has a pole outside |z| = " << Supervisor<2>::kMaxControllerPole
              << " (controller_poles): the supervisor refuses it as unstable_controller. A near pole-zero"
                 " cancellation in the model (an order too high) gives one\n";
    return kExitBadInput;
  }
  return kExitOk;
}

/// The schedule as `selftune replay` reads it back: each event with its time, in order.
json events_json(const Experiment& ex) {
  json events = json::array();
  for (const ExperimentEvent& event : ex.events) {
    json e = event.source;
    e["t"] = event.t;
    events.push_back(std::move(e));
  }
  return events;
}

int run_replay(const std::string& log_path, const std::string& config_path, const std::string& csv_path) {
  std::error_code same_error;
  if (!csv_path.empty() && std::filesystem::equivalent(log_path, csv_path, same_error)) {
    throw InputError("--csv", "--csv " + csv_path + " is the log being replayed: it would be replaced; write elsewhere");
  }
  const RecordedLog log = read_recorded_log(log_path);
  for (const auto& warning : log.warnings) std::cerr << "selftune replay: warning: " << warning << "\n";
  const json patch = config_path.empty() ? json::object() : read_json_file(config_path, "--config");
  if (!patch.is_object()) {
    throw InputError("--config", "--config " + config_path + " must hold a JSON object of settings, not " +
                                     std::string(patch.type_name()));
  }
  // The settings are checked before the output file is touched.
  const LoopSettings settings = patch.empty() ? log.settings
                                              : parse_settings_patch(patch, log.settings, SettingsScope::experiment);
  std::unique_ptr<CsvLog> out;
  if (!csv_path.empty()) {
    const std::vector<std::string> comments = {std::string("selftune ") + SELFTUNE_VERSION + " replay " + log_path,
                                               "settings: " + to_json(settings).dump(),
                                               "units: t s, r y rad, u prbs V, e rad; ident 0 off 1 updating 2 "
                                               "frozen 3 rejected 4 no response"};
    out = std::make_unique<CsvLog>(csv_path, settings.estimator.order, comments, CsvLog::Open::replace);
  }
  std::function<void(const Sample&)> on_sample;
  if (out) on_sample = [&out](const Sample& s) { out->write(s); };
  const ReplayResult result = replay_log(log, patch, on_sample);
  if (out && out->close() != 0) {
    std::cerr << "selftune replay: " << csv_path << ": " << out->error_text() << "\n";
    return kExitFailure;
  }
  std::cout << to_json(result).dump(2) << "\n";
  return kExitOk;
}

/// The signal that asked `selftune run` to stop, or 0.
std::atomic<int> g_run_stop_signal{0};

void on_run_stop_signal(int signal_number) { g_run_stop_signal.store(signal_number, std::memory_order_relaxed); }

int run_run(const std::string& path, const std::string& csv_path) {
  const Experiment ex = load_experiment(path);
  // Ctrl-C, SIGTERM or a closed terminal end the run between samples, like its end: the plant
  // gets 0 V, the log is flushed and the summary of the samples run is printed.
  struct sigaction action {};
  action.sa_handler = on_run_stop_signal;
  sigemptyset(&action.sa_mask);
  for (const int signal_number : {SIGINT, SIGTERM, SIGHUP}) sigaction(signal_number, &action, nullptr);
  std::unique_ptr<CsvLog> log;
  std::function<void()> open_log;
  if (!csv_path.empty()) {
    // Checked now, opened at the first sample: a plant that fails to start (an external child
    // that is not found or prints nothing) must not empty the log of an earlier run.
    const std::filesystem::path file(csv_path);
    const std::filesystem::path folder = file.has_parent_path() ? file.parent_path() : std::filesystem::path(".");
    const bool exists = access(csv_path.c_str(), F_OK) == 0;
    if (exists ? access(csv_path.c_str(), W_OK) != 0 : access(folder.c_str(), W_OK) != 0) {
      throw InputError("--csv", "--csv " + csv_path + ": cannot write " + (exists ? file : folder).string() + ": " +
                                    std::strerror(errno));
    }
    std::vector<std::string> comments = {std::string("selftune ") + SELFTUNE_VERSION + " run " + path,
                                         "experiment: " + (ex.name.empty() ? std::string("(unnamed)") : ex.name),
                                         "settings: " + to_json(ex.settings).dump(),
                                         "plant: " + (ex.external ? to_json(*ex.external) : to_json(ex.plant)).dump(),
                                         "events: " + events_json(ex).dump(),
                                         "units: t s, r y rad, u prbs V, e rad; ident 0 off 1 updating 2 frozen 3 "
                                         "rejected 4 no response"};
    open_log = [&log, &csv_path, &ex, comments] {
      log = std::make_unique<CsvLog>(csv_path, ex.settings.estimator.order, comments, CsvLog::Open::replace);
    };
  }
  std::function<void(const Sample&)> on_sample;
  if (open_log) {
    on_sample = [&log, &open_log](const Sample& s) {
      if (!log) open_log();
      log->write(s);
    };
  }
  const RunSummary summary = run_experiment(ex, on_sample, &g_run_stop_signal);
  if (open_log && !log) open_log();  // the plant started but no sample ran: a log with its header
  if (log && log->close() != 0) {
    std::cerr << "selftune run: " << csv_path << ": " << log->error_text() << " (" << log->rows_on_disk()
              << " rows written)\n";
    return kExitFailure;
  }
  std::cout << to_json(summary).dump(2) << "\n";
  if (summary.interrupted_by != 0) {
    std::cerr << "selftune run: interrupted by " << strsignal(summary.interrupted_by) << " after " << summary.samples
              << " samples; the plant is at 0 V\n";
    return 128 + summary.interrupted_by;
  }
  if (summary.fault) {
    std::cerr << "selftune run: " << summary.fault->reason << " fault at t = " << summary.fault->t << " s (sample "
              << summary.fault->sample << "): " << summary.fault->detail << "\n";
    return kExitFailure;
  }
  return kExitOk;
}

/// The command line of process `pid`, NUL-separated arguments, or empty.
std::vector<std::string> process_arguments(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/cmdline", std::ios::binary);
  std::vector<std::string> args;
  for (std::string arg; std::getline(in, arg, '\0');) args.push_back(arg);
  return args;
}

bool is_selftune_serve(pid_t pid) {
  const auto args = process_arguments(pid);
  if (args.size() < 2 || args[1] != "serve") return false;
  const auto slash = args[0].rfind('/');
  return args[0].substr(slash == std::string::npos ? 0 : slash + 1) == "selftune";
}

/// `selftune stop`: mode off at 0 V in every `selftune serve` this user may signal (or in
/// `pid`), without HTTP. Each server answers SIGUSR1 sent with sigqueue once its loop has
/// applied the stop, with SIGURG carrying the same value back.
int run_stop(int pid_option) {
  std::vector<pid_t> targets;
  if (pid_option > 0) {
    if (!is_selftune_serve(pid_option)) {
      std::cerr << "selftune stop: process " << pid_option << " is not a selftune serve\n";
      return kExitBadInput;
    }
    targets.push_back(pid_option);
  } else {
    for (const auto& entry : std::filesystem::directory_iterator("/proc")) {
      const std::string name = entry.path().filename().string();
      if (name.find_first_not_of("0123456789") != std::string::npos) continue;
      const pid_t pid = std::stoi(name);
      if (pid != getpid() && is_selftune_serve(pid)) targets.push_back(pid);
    }
  }
  if (targets.empty()) {
    std::cerr << "selftune stop: no selftune serve process found\n";
    return kExitBadInput;
  }
  sigset_t reply;
  sigemptyset(&reply);
  sigaddset(&reply, SIGURG);
  pthread_sigmask(SIG_BLOCK, &reply, nullptr);
  std::random_device random;
  int failures = 0;
  for (const pid_t pid : targets) {
    const int nonce = static_cast<int>(random() % (1u << 30)) + 1;
    sigval value{};
    value.sival_int = nonce;
    if (sigqueue(pid, SIGUSR1, value) != 0) {
      std::cerr << "selftune stop: pid " << pid << ": " << std::strerror(errno) << "\n";
      ++failures;
      continue;
    }
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(2);
    int answer = 0;
    while (answer == 0) {
      const auto left = deadline - std::chrono::steady_clock::now();
      if (left <= std::chrono::nanoseconds::zero()) break;
      const auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(left).count();
      const timespec timeout{static_cast<time_t>(ns / 1'000'000'000), static_cast<long>(ns % 1'000'000'000)};
      siginfo_t info{};
      if (sigtimedwait(&reply, &info, &timeout) != SIGURG) continue;
      if (info.si_pid == pid && std::abs(info.si_value.sival_int) == nonce) answer = info.si_value.sival_int;
    }
    if (answer > 0) {
      std::cout << "selftune stop: pid " << pid << ": mode off, output 0 V\n";
    } else {
      std::cout << "selftune stop: pid " << pid << ": stop sent, but "
                << (answer < 0 ? "the loop did not acknowledge it within 1 s" : "no answer within 2 s") << "\n";
      ++failures;
    }
  }
  return failures == 0 ? kExitOk : kExitFailure;
}

}  // namespace

int cli_main(int argc, char** argv) {
  CLI::App app{"SelfTune: self-tuning pole-placement position control of a DC servo motor"};
  app.set_version_flag("--version", std::string("selftune ") + SELFTUNE_VERSION);
  app.require_subcommand(1);

  std::string experiment_path, csv_path;
  auto* run = app.add_subcommand("run", "Run an experiment on virtual time and print its JSON summary");
  run->add_option("experiment", experiment_path, "Experiment JSON file")->required();
  run->add_option("--csv", csv_path, "Write the sample log to this CSV file");

  MotorParams motor;
  double model_Ts = 0.05;
  bool model_json = false;
  auto* model = app.add_subcommand("model", "Print the exact ZOH discrete model of the motor");
  model->add_option("--La", motor.La, "Armature inductance, H");
  model->add_option("--Ra", motor.Ra, "Armature resistance, ohm");
  model->add_option("--Jm", motor.Jm, "Rotor inertia, kg m^2");
  model->add_option("--Bm", motor.Bm, "Viscous friction, N m s/rad");
  model->add_option("--Kb", motor.Kb, "Back-EMF constant, V s/rad");
  model->add_option("--Km", motor.Km, "Torque constant, N m/A");
  model->add_option("--Ts", model_Ts, "Sample time, s");
  model->add_flag("--json", model_json, "Print JSON");

  std::string design_model;
  double zeta = 1.0, wn = 2.0, design_Ts = 0.05, observer_pole = 0.0;
  bool design_json_flag = false;
  auto* design = app.add_subcommand("design", "Pole-placement PID for an ARX model (corrected eq 21)");
  design->add_option("--model", design_model, "a1,a2,b1,b2 or a1,a2,a3,b1,b2,b3")->required()->allow_extra_args(false);
  design->add_option("--zeta", zeta, "Damping of the desired closed-loop pair");
  design->add_option("--wn", wn, "Natural frequency, rad/s");
  design->add_option("--Ts", design_Ts, "Sample time, s");
  design->add_option("--observer-pole", observer_pole,
                     "Where the other closed-loop poles go, [0, 0.9]; 0 (the paper) is the origin");
  design->add_flag("--json", design_json_flag, "Print JSON");

  ServeArgs serve_args;
  serve_args.options.web_dir = SELFTUNE_WEB_DIR;
  bool no_realtime = false;
  auto* serve = app.add_subcommand("serve", "Run the loop in real time and serve the API and dashboard");
  serve->add_option("--driver", serve_args.options.driver,
                    "sim (default), comedi, or external (the child process of the config's plant.external)");
  serve->add_option("--config", serve_args.config_path,
                    "JSON settings: loop settings, \"plant\" (the simulator's, or {\"external\": {...}}), \"comedi\"");
  auto* period = serve->add_option("--period", serve_args.options.period_s, "Sample period, s (0.0005 .. 1)");
  serve->add_option("--bind", serve_args.options.bind, "Address to listen on (default 127.0.0.1)");
  serve->add_option("--port", serve_args.options.port, "Port (default 8080; 0 picks a free one)");
  serve->add_option("--log-dir", serve_args.options.log_dir, "Folder for run logs (default selftune-logs)");
  serve->add_option("--token", serve_args.options.token, "Bearer token required by every write endpoint");
  serve->add_option("--web-dir", serve_args.options.web_dir, "Dashboard files to serve");
  serve->add_option("--max-stream-clients", serve_args.options.max_stream_clients, "Concurrent /api/stream clients");
  serve->add_flag("--no-realtime", no_realtime, "Do not ask for SCHED_FIFO and mlockall");
  serve->add_option("--rt-cpu", serve_args.rt_cpu,
                    "CPU for the loop thread, kept free of the others; -1: not pinned "
                    "(default: the highest CPU this process may use, given two or more)")
      ->check(CLI::Range(-1, CPU_SETSIZE - 1));
  serve->add_option("--max-overruns", serve_args.options.max_overruns,
                    "Overrunning samples in a row that put the loop in fault (default 3)")
      ->check(CLI::Range(1, 1000000));

  serve->add_option("--fast-forward", serve_args.options.fast_forward_s,
                    "Simulator only: run the first SECONDS of loop time as fast as the machine allows, then in "
                    "real time (0 .. 3600; the dashboard shows them as history)");
  serve->add_option("--allowed-host", serve_args.options.allowed_hosts,
                    "Another Host name clients use (a reverse proxy: lab.example.org or name:port); repeatable");

  std::string replay_log_path, replay_config, replay_csv;
  auto* replay = app.add_subcommand(
      "replay", "Re-run identification over a recorded log's y and u; print the estimates and the model's fit");
  replay->add_option("log", replay_log_path, "CSV log of selftune run --csv or of a server run")->required();
  replay->add_option("--config", replay_config, "JSON settings to replay with instead of the log's (estimator, prbs, ...)");
  replay->add_option("--csv", replay_csv, "Write the replayed samples to this CSV file");

  int stop_pid = 0;
  auto* stop = app.add_subcommand("stop", "Put every running selftune serve (or --pid) in mode off at 0 V, without HTTP");
  stop->add_option("--pid", stop_pid, "Only this server process");

  try {
    app.parse(argc, argv);
  } catch (const CLI::CallForHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForAllHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForVersion& e) {
    return app.exit(e);
  } catch (const CLI::ParseError& e) {
    app.exit(e);
    return kExitBadInput;
  }

  try {
    if (*run) return run_run(experiment_path, csv_path);
    if (*serve) {
      serve_args.period_given = period->count() > 0;
      serve_args.options.try_realtime = !no_realtime;
      return serve_main(serve_args);
    }
    if (*stop) return run_stop(stop_pid);
    if (*replay) return run_replay(replay_log_path, replay_config, replay_csv);
    if (*model) return run_model(motor, model_Ts, model_json);
    if (*design) return run_design(design_model, zeta, wn, design_Ts, observer_pole, design_json_flag);
  } catch (const InputError& e) {
    std::cerr << "selftune: " << e.what() << "\n";
    return kExitBadInput;
  } catch (const DriverError& e) {  // a plant that cannot start: a start-up refusal, like bad input
    std::cerr << "selftune: " << e.what() << "\n";
    return kExitBadInput;
  } catch (const std::exception& e) {
    std::cerr << "selftune: " << e.what() << "\n";
    return kExitFailure;
  }
  return kExitBadInput;
}

}  // namespace selftune
