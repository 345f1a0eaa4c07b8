#pragma once
// A real `selftune serve` process on a free port, for API tests: started with posix_spawn,
// its first stdout line read for the port, stopped with SIGTERM (or killed) at the end.

#include <doctest/doctest.h>
#include <httplib.h>
#undef _res
#include <nlohmann/json.hpp>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <random>
#include <string>
#include <thread>
#include <vector>

extern char** environ;

namespace selftune::testing {

inline std::string make_temp_dir(const std::string& stem) {
  std::random_device rd;
  const auto dir = std::filesystem::temp_directory_path() / (stem + "-" + std::to_string(rd()));
  std::filesystem::create_directories(dir);
  return dir.string();
}

class ServerProcess {
 public:
  /// Starts `selftune serve --port 0 --log-dir DIR ARGS...`; fails the test if it does not
  /// announce its port within 10 s.
  explicit ServerProcess(std::vector<std::string> args, std::string log_dir = "") : log_dir_(std::move(log_dir)) {
    if (log_dir_.empty()) log_dir_ = make_temp_dir("selftune-api");
    std::vector<std::string> argv = {SELFTUNE_BINARY, "serve", "--port", "0", "--log-dir", log_dir_};
    argv.insert(argv.end(), args.begin(), args.end());
    start(argv);
  }

  ~ServerProcess() {
    if (pid_ > 0) {
      kill(pid_, SIGKILL);
      waitpid(pid_, nullptr, 0);
    }
    if (out_ != nullptr) std::fclose(out_);
  }

  [[nodiscard]] int port() const { return port_; }
  [[nodiscard]] pid_t pid() const { return pid_; }
  [[nodiscard]] const std::string& log_dir() const { return log_dir_; }
  [[nodiscard]] const std::string& banner() const { return banner_; }

  [[nodiscard]] std::unique_ptr<httplib::Client> client() const {
    auto c = std::make_unique<httplib::Client>("127.0.0.1", port_);
    c->set_read_timeout(10, 0);
    c->set_connection_timeout(5, 0);
    return c;
  }

  /// Sends `signal` and waits for the exit; returns {exit status or -signal, seconds taken}.
  std::pair<int, double> stop(int signal_number = SIGTERM) {
    const auto start = std::chrono::steady_clock::now();
    kill(pid_, signal_number);
    int raw = 0;
    waitpid(pid_, &raw, 0);
    pid_ = -1;
    const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    return {WIFEXITED(raw) ? WEXITSTATUS(raw) : -WTERMSIG(raw), seconds};
  }

 private:
  void start(const std::vector<std::string>& argv) {
    int pipe_fds[2];
    REQUIRE(pipe(pipe_fds) == 0);
    std::vector<char*> raw;
    for (const auto& a : argv) raw.push_back(const_cast<char*>(a.c_str()));
    raw.push_back(nullptr);
    pid_ = fork();
    REQUIRE(pid_ >= 0);
    if (pid_ == 0) {
      // The server dies with the test, even if the test crashes: no orphan holding ctest's pipes.
      prctl(PR_SET_PDEATHSIG, SIGKILL);
      dup2(pipe_fds[1], STDOUT_FILENO);
      close(pipe_fds[0]);
      close(pipe_fds[1]);
      execv(raw[0], raw.data());
      _exit(127);
    }
    close(pipe_fds[1]);
    out_ = fdopen(pipe_fds[0], "r");
    char line[512];
    // The server prints "selftune: serving http://127.0.0.1:PORT/ ..." once it listens.
    REQUIRE_MESSAGE(std::fgets(line, sizeof line, out_) != nullptr, "selftune serve exited before listening");
    banner_ = line;
    const auto colon = banner_.find("127.0.0.1:");
    REQUIRE(colon != std::string::npos);
    port_ = std::stoi(banner_.substr(colon + 10));
    // Wait until the loop has published a first sample.
    auto c = client();
    for (int i = 0; i < 100; ++i) {
      auto res = c->Get("/api/state");
      if (res && res->status == 200 && !nlohmann::json::parse(res->body)["sample"].is_null()) return;
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    FAIL("the server never published a sample");
  }

  std::string log_dir_;
  pid_t pid_ = -1;
  FILE* out_ = nullptr;
  int port_ = 0;
  std::string banner_;
};

/// GET `path`, which must answer 200 with JSON.
inline nlohmann::json get_json(httplib::Client& c, const std::string& path) {
  auto res = c.Get(path);
  REQUIRE(res);
  REQUIRE_MESSAGE(res->status == 200, path << " -> " << res->status << " " << res->body);
  return nlohmann::json::parse(res->body);
}

/// Polls /api/state until `predicate(state)` holds or `seconds` pass; returns the last state.
template <typename P>
nlohmann::json wait_for_state(httplib::Client& c, P predicate, double seconds) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  nlohmann::json state;
  while (std::chrono::steady_clock::now() < deadline) {
    state = get_json(c, "/api/state");
    if (predicate(state)) return state;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  return state;
}

/// Runs `PREFIX selftune ARGS` to completion (PREFIX: a wrapper such as timeout); returns
/// {status, stderr+stdout}.
inline std::pair<int, std::string> run_selftune_under(const std::string& prefix, const std::string& args) {
  const std::string command = prefix + " " + SELFTUNE_BINARY + " " + args + " 2>&1";
  FILE* pipe = popen(command.c_str(), "r");
  std::string out;
  char buffer[4096];
  while (std::size_t n = std::fread(buffer, 1, sizeof buffer, pipe)) out.append(buffer, n);
  const int raw = pclose(pipe);
  return {WIFEXITED(raw) ? WEXITSTATUS(raw) : -1, out};
}

/// Runs `selftune ARGS` to completion (for start-up failures); returns {status, stderr+stdout}.
inline std::pair<int, std::string> run_selftune(const std::string& args) { return run_selftune_under("", args); }

}  // namespace selftune::testing
