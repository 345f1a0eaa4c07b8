#include "server/serve.hpp"

#include <arpa/inet.h>
#include <sched.h>
#include <signal.h>
#include <unistd.h>

#include <cmath>
#include <iostream>
#include <thread>

#include "drivers/sim/sim_driver.hpp"
#include "server/cli.hpp"
#include "server/driver_factory.hpp"
#include "server/http_api.hpp"

namespace selftune {

using nlohmann::json;

namespace {

bool is_loopback(const std::string& address) {
  if (address == "localhost" || address == "::1") return true;
  in_addr v4{};
  if (inet_pton(AF_INET, address.c_str(), &v4) == 1) return (ntohl(v4.s_addr) >> 24) == 127;
  return false;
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

}  // namespace

int serve_main(ServeArgs args) {
  ServeOptions& options = args.options;
  try {
    if (!(std::isfinite(options.period_s) && options.period_s >= 0.0005 && options.period_s <= 1.0)) {
      throw InputError("--period", "--period " + detail::format_value(options.period_s) + " must be in [0.0005, 1] s");
    }
    if (options.port < 0 || options.port > 65535) throw InputError("--port", "--port must be in [0, 65535]");
    if (!is_loopback(options.bind) && options.token.empty()) {
      throw InputError("--token", "binding " + options.bind +
                                      " reaches beyond this machine: give --token so that writes need it");
    }
    if (options.driver != "sim" && options.driver != "comedi") {
      throw InputError("--driver", "--driver \"" + options.driver + "\" must be sim or comedi");
    }
    options.rt_cpu = choose_rt_cpu(args.rt_cpu, options.try_realtime);

    // Settings: defaults, then the config file, then the command line's period.
    json config = args.config_path.empty() ? json::object() : read_json_file(args.config_path, "--config");
    json_detail::require_object(config, "--config");
    json plant_part = config.contains("plant") ? config["plant"] : json::object();
    json driver_part = config.contains(options.driver) ? config[options.driver] : json::object();
    json loop_part = config;
    for (const char* key : {"plant", "comedi", "sim"}) loop_part.erase(key);
    if (!args.period_given && loop_part.contains("sample_time")) {
      options.period_s = json_detail::get_number(loop_part["sample_time"], "sample_time");
    }
    loop_part["sample_time"] = options.period_s;
    const LoopSettings settings = parse_settings_patch(loop_part, LoopSettings{}, SettingsScope::experiment);
    std::optional<SimPlantSettings> plant;
    if (options.driver == "sim") {
      plant = parse_plant_patch(plant_part, SimPlantSettings{});
      json_detail::check_plant_at(*plant, options.period_s, "plant.");
    }

    std::unique_ptr<Driver> driver = make_driver(options.driver, driver_part, plant, options.period_s);

    // Signals go to the thread that waits for them, not to the loop or the HTTP threads.
    sigset_t signals;
    sigemptyset(&signals);
    sigaddset(&signals, SIGINT);
    sigaddset(&signals, SIGTERM);
    pthread_sigmask(SIG_BLOCK, &signals, nullptr);
    signal(SIGPIPE, SIG_IGN);

    ControlServer server(options, settings, plant, std::move(driver));
    const RealtimeStatus status = server.start();
    for (const auto& warning : status.warnings) std::cerr << "selftune: " << warning << "\n";

    httplib::Server http;
    const std::size_t threads = options.max_stream_clients + 8;  // streams hold a thread each
    http.new_task_queue = [threads] { return new httplib::ThreadPool(threads); };
    install_http_api(http, server);
    int port = options.port;
    if (port == 0) {
      port = http.bind_to_any_port(options.bind);
    } else if (!http.bind_to_port(options.bind, port)) {
      port = -1;
    }
    if (port < 0) {
      server.stop();
      std::cerr << "selftune: cannot listen on " << options.bind << ":" << options.port << "\n";
      return kExitBadInput;
    }
    std::cout << "selftune: serving http://" << options.bind << ":" << port << "/ (driver " << options.driver
              << ", period " << options.period_s << " s, logs in " << options.log_dir << ")" << std::endl;
    std::thread http_thread([&http] { http.listen_after_bind(); });

    int received = 0;
    sigwait(&signals, &received);
    std::cerr << "selftune: " << (received == SIGINT ? "SIGINT" : "SIGTERM") << ": output to 0 V, closing logs\n";
    server.stop();  // the motor first
    http.stop();
    http_thread.join();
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
