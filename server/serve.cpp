#include "server/serve.hpp"

#include <arpa/inet.h>
#include <malloc.h>
#include <sched.h>
#include <signal.h>
#include <sys/resource.h>
#include <unistd.h>

#include <atomic>
#include <cmath>
#include <exception>
#include <iostream>
#include <thread>

#include "drivers/sim/sim_driver.hpp"
#include "server/cli.hpp"
#include "server/commissioning_store.hpp"
#include "server/driver_factory.hpp"
#include "server/external_plant_settings.hpp"
#include "server/http_api.hpp"
#include "server/http_server.hpp"

namespace selftune {

using nlohmann::json;

namespace {

/// The server whose output a fatal error must put at 0 V before the process ends.
std::atomic<ControlServer*> g_server{nullptr};

[[noreturn]] void on_terminate() {
  if (ControlServer* server = g_server.load()) server->emergency_stop();
  std::string what = "unknown";
  if (const auto current = std::current_exception()) {
    try {
      std::rethrow_exception(current);
    } catch (const std::exception& e) {
      what = e.what();
    } catch (...) {
    }
  }
  std::cerr << "selftune: fatal: " << what << ": output at 0 V, aborting\n";
  std::abort();
}

void on_fatal_signal(int signal_number) {
  // Not async-signal-safe in general, but the process is lost anyway and a driver write is a
  // single ioctl (Comedi) or a store (simulator): worth trying before the motor is left on.
  if (ControlServer* server = g_server.load()) server->emergency_stop();
  static const char message[] = "selftune: fatal signal: output at 0 V\n";
  const ssize_t written = write(STDERR_FILENO, message, sizeof message - 1);
  static_cast<void>(written);
  signal(signal_number, SIG_DFL);
  raise(signal_number);
}

void install_last_resort_handlers() {
  std::set_terminate(on_terminate);
  struct sigaction action{};
  action.sa_handler = on_fatal_signal;
  sigemptyset(&action.sa_mask);
  action.sa_flags = SA_RESETHAND;
  for (int s : {SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT}) sigaction(s, &action, nullptr);
}

bool is_loopback(const std::string& address) {
  if (address == "localhost" || address == "::1") return true;
  in_addr v4{};
  if (inet_pton(AF_INET, address.c_str(), &v4) == 1) return (ntohl(v4.s_addr) >> 24) == 127;
  return false;
}

bool is_ip_address(const std::string& address) {
  in_addr v4{};
  in6_addr v6{};
  return address == "localhost" || inet_pton(AF_INET, address.c_str(), &v4) == 1 ||
         inet_pton(AF_INET6, address.c_str(), &v6) == 1;
}

/// RFC 6750's b64token: what a Bearer header can carry. A token of spaces (once accepted)
/// made every write impossible, since the header value is trimmed.
void check_token(const std::string& token) {
  if (token.empty()) return;
  if (token.size() < 8) throw InputError("--token", "--token needs at least 8 characters: a short one is guessed");
  if (token.size() > 256) throw InputError("--token", "--token is longer than 256 characters");
  for (char c : token) {
    const bool ok = std::isalnum(static_cast<unsigned char>(c)) || c == '-' || c == '.' || c == '_' || c == '~' ||
                    c == '+' || c == '/' || c == '=';
    if (!ok) {
      throw InputError("--token", "--token may hold only letters, digits and - . _ ~ + / = (no spaces or quotes)");
    }
  }
}

std::string cpu_list(const cpu_set_t& set) {
  std::string out;
  for (int cpu = 0; cpu < CPU_SETSIZE; ++cpu) {
    if (!CPU_ISSET(cpu, &set)) continue;
    if (!out.empty()) out += ",";
    out += std::to_string(cpu);
  }
  return out;
}

/// The CPU the loop thread is pinned to (-1: none). Automatic: the highest CPU this process may
/// use, when it may use two or more (taskset and cgroups are respected). Every other thread of
/// the process, all created after this, is kept off that CPU.
int choose_rt_cpu(int requested, bool try_realtime) {
  cpu_set_t allowed;
  CPU_ZERO(&allowed);
  if (sched_getaffinity(0, sizeof allowed, &allowed) != 0) return -1;
  int cpu = -1;
  if (requested == ServeArgs::kRtCpuAuto) {
    if (!try_realtime || CPU_COUNT(&allowed) < 2) return -1;
    for (int i = 0; i < CPU_SETSIZE; ++i) {
      if (CPU_ISSET(i, &allowed)) cpu = i;
    }
  } else if (requested < 0) {
    return -1;
  } else {
    if (requested >= CPU_SETSIZE || !CPU_ISSET(requested, &allowed)) {
      std::string message = "--rt-cpu ";
      message += std::to_string(requested);
      message += " is not a CPU this process may use (";
      message += cpu_list(allowed);
      message += ")";
      throw InputError("--rt-cpu", message);
    }
    cpu = requested;
  }
  if (CPU_COUNT(&allowed) >= 2) {
    cpu_set_t others = allowed;
    CPU_CLR(cpu, &others);
    sched_setaffinity(0, sizeof others, &others);
  }
  return cpu;
}

/// Descriptors for `connections` sockets plus logs and the driver: raises the soft limit to
/// what is needed (up to the hard one); returns how many connections fit.
std::size_t fit_descriptors(std::size_t connections) {
  constexpr rlim_t kReserve = 64;
  rlimit limit{};
  if (getrlimit(RLIMIT_NOFILE, &limit) != 0) return connections;
  const rlim_t wanted = static_cast<rlim_t>(connections) + kReserve;
  if (limit.rlim_cur < wanted) {
    limit.rlim_cur = std::min(wanted, limit.rlim_max);
    setrlimit(RLIMIT_NOFILE, &limit);
    getrlimit(RLIMIT_NOFILE, &limit);
  }
  if (limit.rlim_cur <= kReserve + 8) return 8;
  return std::min<std::size_t>(connections, static_cast<std::size_t>(limit.rlim_cur - kReserve));
}

/// On hardware the first run must not depend on defaults meant for the simulator (soft limits
/// of 1e4 rad, no rate check, 10 V): the config names them, or the server does not start.
void require_first_run_limits(const json& loop_part) {
  std::vector<std::string> missing;
  const json safety = loop_part.contains("safety") && loop_part["safety"].is_object() ? loop_part["safety"] : json::object();
  for (const char* key : {"position_min", "position_max", "max_rate"}) {
    if (!safety.contains(key)) missing.push_back(std::string("safety.") + key);
  }
  if (!loop_part.contains("voltage_limit")) missing.push_back("voltage_limit");
  if (!missing.empty()) {
    std::string list;
    for (const auto& m : missing) list += (list.empty() ? "" : ", ") + m;
    throw InputError(missing.front(), "--driver comedi needs " + list +
                                          " in --config: soft limits inside the rig's usable travel (rad), the "
                                          "fastest believable speed (rad/s) and the largest voltage the motor may "
                                          "get (V), so that a reversed sensor or a runaway stops at 0 V "
                                          "(docs/comedi.md, First run)");
  }
  const double max_rate = json_detail::get_number(safety["max_rate"], "safety.max_rate");
  if (!(max_rate > 0)) {
    throw InputError("safety.max_rate", "safety.max_rate must be > 0 with --driver comedi (0 turns the rate check off)");
  }
}

}  // namespace

int serve_main(ServeArgs args) {
  ServeOptions& options = args.options;
  // Buffers of 128 kB and more (a client's history backlog, serialized history blocks) are
  // mapped and unmapped on their own, so that their memory goes back to the system when freed.
  // By default glibc raises this threshold to the largest block freed so far (up to 32 MB);
  // such buffers then come from the HTTP threads' arenas, whose freed space stays resident:
  // with stream clients coming and going RSS grew for minutes (1.9 MB in 70 s, while the heap
  // in use, measured with heaptrack, was flat). Fixed, it was 17 MB lower and did not grow.
  mallopt(M_MMAP_THRESHOLD, 128 * 1024);
  try {
    if (!(std::isfinite(options.period_s) && options.period_s >= 0.0005 && options.period_s <= 1.0)) {
      throw InputError("--period", "--period " + detail::format_value(options.period_s) + " must be in [0.0005, 1] s");
    }
    if (options.port < 0 || options.port > 65535) throw InputError("--port", "--port must be in [0, 65535]");
    if (!is_ip_address(options.bind)) {
      throw InputError("--bind", "--bind \"" + options.bind + "\" must be an IP address (127.0.0.1, 0.0.0.0, ::)");
    }
    check_token(options.token);
    if (!is_loopback(options.bind) && options.token.empty()) {
      throw InputError("--token", "binding " + options.bind +
                                      " reaches beyond this machine: give --token so that writes need it");
    }
    if (options.max_stream_clients < 1 || options.max_stream_clients > 1000) {
      throw InputError("--max-stream-clients", "--max-stream-clients must be in [1, 1000]");
    }
    if (options.driver != "sim" && options.driver != "comedi" && options.driver != "external") {
      throw InputError("--driver", "--driver \"" + options.driver + "\" must be sim, comedi or external");
    }
    if (!(std::isfinite(options.fast_forward_s) && options.fast_forward_s >= 0.0 && options.fast_forward_s <= 3600.0)) {
      throw InputError("--fast-forward", "--fast-forward " + detail::format_value(options.fast_forward_s) +
                                             " must be in [0, 3600] s");
    }
    if (options.fast_forward_s > 0.0 && options.driver != "sim") {
      throw InputError("--fast-forward", "--fast-forward needs the simulator: a real plant runs in real time");
    }
    http::Limits limits;
    limits.max_connections = fit_descriptors(std::max<std::size_t>(256, options.max_stream_clients + 64));
    if (limits.max_connections < options.max_stream_clients + 8) {
      throw InputError("--max-stream-clients", "--max-stream-clients " + std::to_string(options.max_stream_clients) +
                                                   " needs more file descriptors than ulimit -n allows");
    }
    http::Access access{options.token, options.allowed_hosts};
    options.rt_cpu = choose_rt_cpu(args.rt_cpu, options.try_realtime);

    // Settings: defaults, then the config file, then the command line's period.
    json config = args.config_path.empty() ? json::object() : read_json_file(args.config_path, "--config");
    json_detail::require_object(config, "--config");
    json plant_part = config.contains("plant") ? config["plant"] : json::object();
    json driver_part = config.contains(options.driver) ? config[options.driver] : json::object();
    // An external plant is configured where an experiment names it, in "plant".
    if (names_external_plant(plant_part) != (options.driver == "external")) {
      throw InputError("plant.external", options.driver == "external"
                                             ? "--driver external needs plant.external in --config: {\"plant\": "
                                               "{\"external\": {\"command\": [\"python3\", \"my_plant.py\"]}}}"
                                             : "plant.external needs --driver external");
    }
    if (options.driver == "external") driver_part = plant_part;
    json loop_part = config;
    for (const char* key : {"plant", "comedi", "sim"}) loop_part.erase(key);
    if (!args.period_given && loop_part.contains("sample_time")) {
      options.period_s = json_detail::get_number(loop_part["sample_time"], "sample_time");
    }
    // Checked again here: a "sample_time" from --config must keep to the same range.
    if (!(std::isfinite(options.period_s) && options.period_s >= 0.0005 && options.period_s <= 1.0)) {
      throw InputError(args.period_given ? "--period" : "sample_time",
                       std::string(args.period_given ? "--period " : "sample_time ") +
                           detail::format_value(options.period_s) + " must be in [0.0005, 1] s");
    }
    loop_part["sample_time"] = options.period_s;
    // The first-run rules of a rig. Not for --driver external: its child may be a model or a
    // bridge to a motor, which selftune cannot tell apart (docs/external-plant.md).
    const bool hardware = options.driver == "comedi";
    LoopSettings settings = parse_settings_patch(loop_part, LoopSettings{}, SettingsScope::experiment);
    if (hardware) {
      // A rig starts at 0 V whatever the file says; the controllers wait for commissioning.
      if (settings.mode != Mode::off) {
        std::cerr << "selftune: mode " << to_string(settings.mode)
                  << " from --config waits: the server starts in mode off, and modes other than off are refused "
                     "until the commissioning check has passed\n";
      }
      settings.mode = Mode::off;
      settings.prbs.enabled = false;
      options.require_commissioning = true;
    }
    // What a commissioning result is valid for: the wiring settings and the expected gain sign.
    options.rig_fingerprint = fingerprint_of(options.driver + "\n" + driver_part.dump() + "\ngain_sign " +
                                             std::to_string(settings.supervisor.gain_sign));
    std::optional<SimPlantSettings> plant;
    if (options.driver == "sim") {
      plant = parse_plant_patch(plant_part, SimPlantSettings{});
      json_detail::check_plant_at(*plant, options.period_s, "plant.");
      json_detail::check_setpoint_readable(settings.setpoint, *plant, "setpoint");
    }

    std::unique_ptr<Driver> driver = make_driver(options.driver, driver_part, plant, options.period_s);
    if (hardware) require_first_run_limits(loop_part);  // after the driver's own settings are known good

    // Signals go to the thread that waits for them, not to the loop or the HTTP threads.
    sigset_t signals;
    sigemptyset(&signals);
    for (int s : {SIGINT, SIGTERM, SIGUSR1}) sigaddset(&signals, s);
    pthread_sigmask(SIG_BLOCK, &signals, nullptr);
    signal(SIGPIPE, SIG_IGN);

    ControlServer server(options, settings, plant, std::move(driver));
    g_server = &server;
    struct Forget {
      ~Forget() { g_server = nullptr; }
    } forget;  // whatever way this scope ends, before `server` goes
    install_last_resort_handlers();
    const RealtimeStatus status = server.start();
    for (const auto& warning : status.warnings) std::cerr << "selftune: " << warning << "\n";
    std::cerr << "selftune: driver: " << server.health()["driver_description"].get<std::string>() << "\n";
    if (const json storage = server.runs().storage(); !storage["ok"].get<bool>()) {
      std::cerr << "selftune: warning: " << storage["error"].get<std::string>()
                << ": recorded runs are refused until the folder can be written\n";
    }

    http::Server http(limits, access);
    install_http_api(http, server);
    int port = -1;
    try {
      port = http.listen(options.bind, options.port);
    } catch (const InputError&) {
      throw;
    } catch (const std::exception& e) {
      server.stop();
      std::cerr << "selftune: cannot listen on " << options.bind << ":" << options.port << ": " << e.what() << "\n";
      return kExitBadInput;
    }
    http.start(2);  // two I/O threads: one handler's file read never holds up a STOP
    std::cout << "selftune: serving http://" << options.bind << ":" << port << "/ (driver " << options.driver
              << ", period " << options.period_s << " s, logs in " << options.log_dir << ")" << std::endl;

    for (;;) {
      siginfo_t info{};
      const int received = sigwaitinfo(&signals, &info);
      if (received == SIGUSR1) {
        // STOP without HTTP (`selftune stop`, kill -USR1): mode off, never refused.
        const std::uint64_t seq = server.stop("signal from pid " + std::to_string(info.si_pid)).seq;
        const bool applied = server.settings().wait_applied(seq, std::chrono::seconds(1));
        std::cerr << "selftune: SIGUSR1 from pid " << info.si_pid << ": stopped, mode off, output 0 V"
                  << (applied ? "" : " (not yet acknowledged by the loop)") << "\n";
        if (info.si_code == SI_QUEUE) {
          // The reply of `selftune stop`. SIGURG, whose default action is to do nothing, so a
          // forged sender pid cannot make this process kill anything.
          sigval reply{};
          reply.sival_int = applied ? info.si_value.sival_int : -info.si_value.sival_int;
          sigqueue(info.si_pid, SIGURG, reply);
        }
        continue;
      }
      if (received == SIGINT || received == SIGTERM) {
        std::cerr << "selftune: " << (received == SIGINT ? "SIGINT" : "SIGTERM") << ": output to 0 V, closing logs\n";
        break;
      }
    }
    server.stop();  // the motor first
    http.stop();    // at once: no waiting for slow clients
    return kExitOk;
  } catch (const InputError& e) {
    std::cerr << "selftune serve: " << e.what() << "\n";
    return kExitBadInput;
  } catch (const DriverError& e) {
    std::cerr << "selftune serve: " << e.what() << "\n";
    return kExitBadInput;
  } catch (const std::exception& e) {
    std::cerr << "selftune serve: " << e.what() << "\n";
    return kExitFailure;
  }
}

}  // namespace selftune
