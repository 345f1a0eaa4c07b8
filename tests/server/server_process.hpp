#pragma once
// A real `selftune serve` process on a free port, for API tests: started with posix_spawn,
// its first stdout line read for the port, stopped with SIGTERM (or killed) at the end.

#include <doctest/doctest.h>
#include <httplib.h>
#undef _res
#include <nlohmann/json.hpp>
#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <random>
#include <sstream>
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
  /// announce its port within 10 s. Unless ARGS say otherwise, missed deadlines do not fault
  /// the loop (`--max-overruns 1000000`): on a shared machine a few do happen, and the fault
  /// they cause (a latched STOP) would change the settings a test compares. The tests of that
  /// fault pass their own --max-overruns.
  explicit ServerProcess(std::vector<std::string> args, std::string log_dir = "")
      : ServerProcess(SELFTUNE_BINARY, {}, std::move(args), std::move(log_dir)) {}

  /// The same with another selftune executable (selftune-fakeboard) and extra environment
  /// variables ("NAME=value").
  ServerProcess(const std::string& binary, std::vector<std::string> env, std::vector<std::string> args,
                std::string log_dir = "")
      : log_dir_(std::move(log_dir)), env_(std::move(env)) {
    if (log_dir_.empty()) log_dir_ = make_temp_dir("selftune-api");
    std::vector<std::string> argv = {binary, "serve", "--port", "0", "--log-dir", log_dir_};
    if (std::find(args.begin(), args.end(), "--max-overruns") == args.end()) {
      argv.insert(argv.end(), {"--max-overruns", "1000000"});
    }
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
      for (const auto& e : env_) putenv(const_cast<char*>(e.c_str()));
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
  std::vector<std::string> env_;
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

/// The data rows of a CSV log (comment lines skipped), optionally its header.
inline std::vector<std::vector<std::string>> csv_rows(const std::string& text, std::vector<std::string>* header = nullptr) {
  std::vector<std::vector<std::string>> rows;
  std::istringstream in(text);
  std::string line;
  bool have_header = false;
  while (std::getline(in, line)) {
    if (line.rfind("#", 0) == 0) continue;
    std::vector<std::string> fields;
    std::stringstream ls(line);
    for (std::string f; std::getline(ls, f, ',');) fields.push_back(f);
    if (!have_header) {
      have_header = true;
      if (header) *header = fields;
      continue;
    }
    rows.push_back(fields);
  }
  return rows;
}

inline std::string read_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream text;
  text << in.rdbuf();
  return text.str();
}

/// One Prometheus value of /metrics text.
inline double metric(const std::string& text, const std::string& name) {
  const auto at = text.find("\n" + name + " ");
  REQUIRE_MESSAGE(at != std::string::npos, name);
  return std::stod(text.substr(at + name.size() + 2));
}

/// Resident memory of a process, kB (-1 if it is gone).
inline long rss_kb(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind("VmRSS:", 0) == 0) return std::stol(line.substr(6));
  }
  return -1;
}

/// A plain TCP connection to the server, for requests no HTTP library would send: slow,
/// malformed, oversized, abandoned.
class RawConnection {
 public:
  explicit RawConnection(int port, int receive_buffer = 0) {
    fd_ = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    if (receive_buffer > 0) setsockopt(fd_, SOL_SOCKET, SO_RCVBUF, &receive_buffer, sizeof receive_buffer);
    sockaddr_in address{};
    address.sin_family = AF_INET;
    address.sin_port = htons(static_cast<std::uint16_t>(port));
    address.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    connected_ = connect(fd_, reinterpret_cast<sockaddr*>(&address), sizeof address) == 0;
  }
  ~RawConnection() {
    if (fd_ >= 0) close(fd_);
  }
  RawConnection(const RawConnection&) = delete;
  RawConnection& operator=(const RawConnection&) = delete;

  [[nodiscard]] bool connected() const { return connected_; }
  [[nodiscard]] int fd() const { return fd_; }

  /// False once the server has closed or reset the connection.
  bool send(const std::string& data) {
    std::size_t sent = 0;
    while (sent < data.size()) {
      const ssize_t n = ::send(fd_, data.data() + sent, data.size() - sent, MSG_NOSIGNAL);
      if (n <= 0) return false;
      sent += static_cast<std::size_t>(n);
    }
    return true;
  }

  /// Reads until the server closes, `stop_at` appears, or `seconds` pass.
  std::string read(double seconds, const std::string& stop_at = "") {
    std::string out;
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
    char buffer[65536];
    for (;;) {
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
      if (left.count() <= 0) break;
      pollfd p{fd_, POLLIN, 0};
      if (poll(&p, 1, static_cast<int>(left.count())) <= 0) break;
      const ssize_t n = ::recv(fd_, buffer, sizeof buffer, 0);
      if (n <= 0) {
        closed_by_peer_ = true;
        break;
      }
      out.append(buffer, static_cast<std::size_t>(n));
      if (!stop_at.empty() && out.find(stop_at) != std::string::npos) break;
    }
    return out;
  }

  /// Reads one response (headers and a Content-Length body); its status, 0 if none came.
  int response(double seconds, std::string* text = nullptr) {
    std::string got = read(seconds, "\r\n\r\n");
    const auto end = got.find("\r\n\r\n");
    if (end != std::string::npos) {
      const auto length_at = got.find("Content-Length: ");
      if (length_at != std::string::npos && length_at < end) {
        const std::size_t length = std::stoul(got.substr(length_at + 16));
        while (got.size() < end + 4 + length) {
          const std::string more = read(seconds);
          if (more.empty()) break;
          got += more;
        }
      }
    }
    if (text) *text = got;
    if (got.rfind("HTTP/1.", 0) != 0 || got.size() < 12) return 0;
    return std::stoi(got.substr(9, 3));
  }

  [[nodiscard]] bool closed_by_peer() const { return closed_by_peer_; }

  /// Closes with a reset instead of the orderly close: no TIME_WAIT left behind.
  void abort() {
    linger l{1, 0};
    setsockopt(fd_, SOL_SOCKET, SO_LINGER, &l, sizeof l);
    close(fd_);
    fd_ = -1;
  }

 private:
  int fd_ = -1;
  bool connected_ = false;
  bool closed_by_peer_ = false;
};

/// Sends `request` on a fresh connection; returns the status of the answer (0 if none).
inline int raw_status(int port, const std::string& request, std::string* text = nullptr, double seconds = 5) {
  RawConnection c(port);
  if (!c.connected() || !c.send(request)) return 0;
  return c.response(seconds, text);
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
