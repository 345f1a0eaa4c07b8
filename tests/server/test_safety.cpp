// Server safety (issue "STOP always gets through"): stream churn, hostile pages, slowloris,
// floods, storage faults, and the STOP paths that need no HTTP. Each case reproduces a way
// the server once broke and prints the figure it measures.
#include <doctest/doctest.h>

#include <sys/mount.h>
#include <sys/stat.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <mutex>
#include <numeric>

#include "server_process.hpp"

using namespace selftune::testing;
using nlohmann::json;
namespace fs = std::filesystem;

namespace {

double env_seconds(const char* name, double fallback) {
  const char* text = std::getenv(name);
  return text ? std::atof(text) : fallback;
}

/// Under ThreadSanitizer (the tsan preset sets it) everything is several times slower and
/// memory is shadowed: the cases look for races and deadlocks there, not for figures.
bool under_tsan() { return std::getenv("SELFTUNE_TSAN") != nullptr; }

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

double quantile(std::vector<double> v, double q) {
  if (v.empty()) return NAN;
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, static_cast<std::size_t>(q * static_cast<double>(v.size())))];
}

std::string host_header(int port) { return "Host: 127.0.0.1:" + std::to_string(port) + "\r\n"; }

std::string post_request(int port, const std::string& body, const std::string& extra_headers,
                         const std::string& path = "/api/commands") {
  return "POST " + path + " HTTP/1.1\r\n" + host_header(port) + extra_headers +
         "Content-Length: " + std::to_string(body.size()) + "\r\nConnection: close\r\n\r\n" + body;
}

/// A STOP on a fresh connection: seconds until the answer, and whether it said applied.
std::pair<double, bool> timed_stop(int port) {
  const auto t0 = std::chrono::steady_clock::now();
  httplib::Client c("127.0.0.1", port);
  c.set_read_timeout(10, 0);
  auto res = c.Post("/api/commands", R"({"mode": "off"})", "application/json");
  const double elapsed = seconds_since(t0);
  if (!res || res->status != 200) return {elapsed, false};
  return {elapsed, json::parse(res->body)["applied"].get<bool>()};
}

/// Slowloris: connections that send a request one header byte at a time and never finish.
/// The server ends each after its request timeout; like a real attacker, this opens another.
class Slowloris {
 public:
  Slowloris(int port, int count) : port_(port) {
    for (int i = 0; i < count; ++i) threads_.emplace_back([this] { attack(); });
  }
  ~Slowloris() {
    stop_ = true;
    for (auto& t : threads_) t.join();
  }
  [[nodiscard]] int opened() const { return opened_.load(); }
  [[nodiscard]] int open_now() const { return open_.load(); }

 private:
  void attack() {
    while (!stop_) {
      RawConnection c(port_);
      if (!c.connected()) {
        std::this_thread::sleep_for(std::chrono::milliseconds(100));
        continue;
      }
      ++opened_;
      ++open_;
      bool alive = c.send("GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ");
      while (alive && !stop_) {
        for (int i = 0; i < 10 && !stop_; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(100));
        alive = c.send("a") && !c.closed_by_peer();
        if (alive) c.read(0.0);  // notices a close
      }
      --open_;
    }
  }
  int port_;
  std::atomic<bool> stop_{false};
  std::atomic<int> opened_{0}, open_{0};
  std::vector<std::thread> threads_;
};

/// Stream clients that read everything (httplib, SSE), for as long as they live.
class Streams {
 public:
  Streams(const ServerProcess& server, int count) {
    for (int i = 0; i < count; ++i) {
      threads_.emplace_back([this, &server] {
        auto c = server.client();
        c->Get("/api/stream", [this](const char*, std::size_t n) {
          bytes_ += static_cast<long>(n);
          return !stop_.load();
        });
      });
    }
  }
  ~Streams() {
    stop_ = true;
    for (auto& t : threads_) t.join();
  }
  [[nodiscard]] long bytes() const { return bytes_.load(); }

 private:
  std::atomic<bool> stop_{false};
  std::atomic<long> bytes_{0};
  std::vector<std::thread> threads_;
};

json config_of(const ServerProcess& server) {
  auto c = server.client();
  return get_json(*c, "/api/config");
}

bool can_mount_tmpfs() { return geteuid() == 0; }

/// A small tmpfs at a new temporary folder (root only); unmounted by the destructor.
struct Tmpfs {
  std::string path;
  bool mounted = false;
  Tmpfs(const std::string& stem, const std::string& options) : path(make_temp_dir(stem)) {
    mounted = mount("tmpfs", path.c_str(), "tmpfs", 0, options.c_str()) == 0;
  }
  void remount_read_only() const { mount("tmpfs", path.c_str(), "tmpfs", MS_REMOUNT | MS_RDONLY, nullptr); }
  ~Tmpfs() {
    if (mounted) umount2(path.c_str(), MNT_DETACH);
  }
};

}  // namespace

TEST_CASE("stream churn: 8 clients opening and dropping /api/stream, the API answers throughout") {
  const double seconds = env_seconds("SELFTUNE_CHURN_SECONDS", 60);
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  std::atomic<bool> stop{false};
  std::atomic<long> connects{0}, hellos{0};
  std::vector<std::thread> threads;
  for (int i = 0; i < 8; ++i) {
    threads.emplace_back([&, i] {
      const bool websocket = i % 2 == 1;
      while (!stop) {
        RawConnection c(server.port());
        if (!c.connected()) continue;
        ++connects;
        std::string request = "GET /api/stream HTTP/1.1\r\n" + host_header(server.port());
        if (websocket) {
          request += "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
                     "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
        }
        c.send(request + "\r\n");
        // Half of them leave at once, half after the first event; resets leave no TIME_WAIT.
        if (i < 4) {
          c.abort();
          if (under_tsan()) std::this_thread::sleep_for(std::chrono::milliseconds(10));
          continue;
        }
        if (!c.read(2.0, websocket ? "status" : "event: status").empty()) ++hellos;
        c.abort();
      }
    });
  }
  // The API is watched all the while, a request every 20 ms (a command every tenth), on a
  // fresh connection each time (it waits in the kernel's accept queue behind the churn) and
  // on a kept-alive one (as an open dashboard's are).
  std::vector<double> fresh, kept;
  int failures = 0, commands = 0;
  const auto t0 = std::chrono::steady_clock::now();
  auto fresh_client = server.client();
  fresh_client->set_read_timeout(under_tsan() ? 10 : 2, 0);
  auto kept_client = server.client();
  kept_client->set_keep_alive(true);
  kept_client->set_read_timeout(under_tsan() ? 10 : 2, 0);
  for (int i = 0; seconds_since(t0) < seconds; ++i) {
    httplib::Client& client = i % 2 == 0 ? *fresh_client : *kept_client;
    const auto r0 = std::chrono::steady_clock::now();
    auto res = i % 10 == 9 ? (++commands, client.Post("/api/commands", json{{"setpoint", 0.001 * commands}}.dump(),
                                                       "application/json"))
                           : client.Get("/api/state");
    (i % 2 == 0 ? fresh : kept).push_back(seconds_since(r0));
    if (!res || res->status != 200) ++failures;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  stop = true;
  for (auto& t : threads) t.join();
  MESSAGE("stream churn: " << connects.load() << " stream connects (" << hellos.load() << " read their first event) in "
                           << seconds << " s; " << fresh.size() + kept.size() << " API requests, " << failures
                           << " failed; latency on a fresh connection p99 " << quantile(fresh, 0.99) * 1e3
                           << " ms, max " << quantile(fresh, 1.0) * 1e3 << " ms; kept alive p99 "
                           << quantile(kept, 0.99) * 1e3 << " ms, max " << quantile(kept, 1.0) * 1e3 << " ms");
  CHECK(connects.load() > (under_tsan() ? 500 : 2000));
  CHECK(hellos.load() > (under_tsan() ? 10 : 100));
  CHECK(failures == 0);
  CHECK(quantile(fresh, 1.0) < (under_tsan() ? 10.0 : 2.0));
  CHECK(quantile(kept, 1.0) < (under_tsan() ? 10.0 : 1.0));
  // Every dropped stream is gone from the hub.
  auto c = server.client();
  const json state = wait_for_state(*c, [](const json& s) { return s["stream_clients"] == 0; }, 5);
  CHECK(state["stream_clients"] == 0);
  CHECK(state["settings"]["setpoint"].get<double>() == doctest::Approx(0.001 * commands));
  const auto [status, taken] = server.stop();
  CHECK(status == 0);
  CHECK(taken < 2.0);
}

TEST_CASE("STOP gets through 80 slowloris connections and 64 open streams, and SIGTERM does not wait for them") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  Streams streams(server, 64);
  Slowloris slowloris(server.port(), 80);
  auto c = server.client();
  wait_for_state(*c, [](const json& s) { return s["stream_clients"] == 64; }, 10);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  REQUIRE(get_json(*c, "/api/state")["stream_clients"] == 64);
  std::vector<double> latencies;
  int not_applied = 0;
  for (int i = 0; i < 40; ++i) {
    REQUIRE(c->Post("/api/commands", R"({"mode": "pd", "setpoint": 0.5})", "application/json")->status == 200);
    const auto [seconds, applied] = timed_stop(server.port());
    latencies.push_back(seconds);
    if (!applied) ++not_applied;
    const json state = get_json(*c, "/api/state");
    CHECK(state["status"]["mode"] == "off");
    CHECK(state["sample"]["u"] == 0.0);
  }
  const double p50 = quantile(latencies, 0.5), p99 = quantile(latencies, 0.99);
  MESSAGE("STOP under " << slowloris.open_now() << " slowloris connections (" << slowloris.opened()
                        << " opened so far) and 64 streams: applied and answered in p50 " << p50 * 1e3 << " ms, p99 "
                        << p99 * 1e3 << " ms, max " << quantile(latencies, 1.0) * 1e3 << " ms");
  CHECK(not_applied == 0);
  CHECK(p99 < 0.2);
  CHECK(streams.bytes() > 0);
  const auto [status, seconds] = server.stop();
  MESSAGE("SIGTERM with them all still open: exit " << status << " in " << seconds * 1e3 << " ms");
  CHECK(status == 0);
  CHECK(seconds < 1.0);
}

TEST_CASE("a flood of idle connections beyond the connection cap: the oldest are closed, STOP still answered") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  std::vector<std::unique_ptr<RawConnection>> idle;
  for (int i = 0; i < 400; ++i) idle.push_back(std::make_unique<RawConnection>(server.port()));
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  const auto [seconds, applied] = timed_stop(server.port());
  auto c = server.client();
  auto res = c->Get("/metrics");
  CHECK(applied);
  REQUIRE_MESSAGE(res, "GET /metrics after the STOP: " << httplib::to_string(res.error()));
  const std::string metrics = res->body;
  MESSAGE("400 idle connections: STOP answered in " << seconds * 1e3 << " ms; open now "
                                                     << metric(metrics, "selftune_http_connections") << ", evicted "
                                                     << metric(metrics, "selftune_http_connections_evicted_total"));
  CHECK(seconds < 0.5);
  CHECK(metric(metrics, "selftune_http_connections") <= 257);  // the cap, plus this request's until its victim closes
  CHECK(metric(metrics, "selftune_http_connections_evicted_total") >= 140);
}

TEST_CASE("STOP is never refused: with the loop's command queue full it is applied after what was queued") {
  // At 1 s a sample, 64 commands fill the queue before the loop takes them.
  ServerProcess server({"--period", "1", "--no-realtime"});
  std::vector<std::thread> senders;
  std::atomic<int> ok{0}, busy{0};
  for (int i = 0; i < 70; ++i) {
    senders.emplace_back([&, i] {
      httplib::Client c("127.0.0.1", server.port());
      c.set_read_timeout(10, 0);
      auto res = c.Post("/api/commands", json{{"mode", "pd"}, {"setpoint", 0.01 * i}}.dump(), "application/json");
      if (res && res->status == 200) ++ok;
      if (res && res->status == 409) ++busy;
    });
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  const auto [seconds, applied] = timed_stop(server.port());
  for (auto& t : senders) t.join();
  MESSAGE("70 commands at once into a 64-slot queue: " << ok.load() << " taken, " << busy.load()
                                                        << " refused busy; STOP applied " << applied << " in "
                                                        << seconds << " s");
  if (!under_tsan()) CHECK(busy.load() >= 1);  // there, 70 requests take longer than a period to arrive
  CHECK(applied);
  auto c = server.client();
  const json state = wait_for_state(*c, [](const json& s) { return s["status"]["mode"] == "off"; }, 3);
  CHECK(state["settings"]["mode"] == "off");
  CHECK(state["status"]["mode"] == "off");  // nothing queued before it ran after it
}

TEST_CASE("cross-site pages, DNS rebinding and duplicate keys are refused and change nothing") {
  ServerProcess server({"--period", "0.01", "--no-realtime", "--allowed-host", "lab.example.org"});
  const int port = server.port();
  const json before = config_of(server);
  const std::string body = R"({"voltage_limit": 1, "setpoint": 0.5})";
  const std::string json_type = "Content-Type: application/json\r\n";
  struct Case {
    std::string what, request;
    int status;
  };
  const std::vector<Case> cases = {
      {"text/plain (a simple request, no preflight)", post_request(port, body, "Content-Type: text/plain\r\n"), 415},
      {"an HTML form", post_request(port, "setpoint=5", "Content-Type: application/x-www-form-urlencoded\r\n"), 415},
      {"multipart form", post_request(port, body, "Content-Type: multipart/form-data; boundary=x\r\n"), 415},
      {"no Content-Type", post_request(port, body, ""), 415},
      {"a foreign Origin", post_request(port, body, json_type + "Origin: http://evil.example\r\n"), 403},
      {"Origin null (a sandboxed frame)", post_request(port, body, json_type + "Origin: null\r\n"), 403},
      {"our address on another port", post_request(port, body, json_type + "Origin: http://127.0.0.1:1\r\n"), 403},
      {"a form POST to runs", post_request(port, R"({"kind":"step","to":3})", "Content-Type: text/plain\r\n", "/api/runs"),
       415},
      {"PATCH config as text", "PATCH /api/config HTTP/1.1\r\n" + host_header(port) +
                                   "Content-Type: text/plain\r\nContent-Length: 17\r\n\r\n{\"setpoint\": 0.5}", 415},
      {"rebinding: a foreign Host",
       "POST /api/commands HTTP/1.1\r\nHost: attacker.example:" + std::to_string(port) + "\r\n" + json_type +
           "Content-Length: " + std::to_string(body.size()) + "\r\n\r\n" + body, 403},
      {"rebinding read: a foreign Host on GET",
       "GET /api/state HTTP/1.1\r\nHost: attacker.example:" + std::to_string(port) + "\r\n\r\n", 403},
      {"rebinding: our name inside theirs",
       "GET /api/config HTTP/1.1\r\nHost: 127.0.0.1.attacker.example\r\n\r\n", 403},
      {"rebinding: localhost on another port", "GET /api/config HTTP/1.1\r\nHost: localhost:1\r\n\r\n", 403},
      {"no Host at all", "GET /api/config HTTP/1.1\r\n\r\n", 400},
      {"duplicate keys", post_request(port, R"({"setpoint": 0.1, "setpoint": 5})", json_type), 400},
      {"nested duplicate keys", post_request(port, R"({"pd": {"kp": 1, "kp": 100}})", json_type), 400},
  };
  for (const auto& c : cases) {
    std::string text;
    const int status = raw_status(port, c.request, &text);
    INFO(c.what << " -> " << text.substr(0, 400));
    CHECK(status == c.status);
    CHECK(text.find("\"error\"") != std::string::npos);
  }
  std::string text;
  raw_status(port, post_request(port, R"({"pd": {"kp": 1, "kp": 100}})", json_type), &text);
  CHECK(text.find("\"field\":\"pd.kp\"") != std::string::npos);
  CHECK(config_of(server) == before);

  // What must keep working: the dashboard's own origin under both loopback names, a proxy's
  // name given with --allowed-host, and clients that send no Origin.
  const std::string ok_body = R"({"setpoint": 0.25})";
  CHECK(raw_status(port, post_request(port, ok_body, json_type + "Origin: http://127.0.0.1:" + std::to_string(port) + "\r\n")) == 200);
  CHECK(raw_status(port, "POST /api/commands HTTP/1.1\r\nHost: localhost:" + std::to_string(port) + "\r\n" + json_type +
                             "Origin: http://localhost:" + std::to_string(port) + "\r\nContent-Length: " +
                             std::to_string(ok_body.size()) + "\r\n\r\n" + ok_body) == 200);
  CHECK(raw_status(port, "POST /api/commands HTTP/1.1\r\nHost: lab.example.org\r\n" + json_type +
                             "Origin: https://lab.example.org\r\nContent-Length: " + std::to_string(ok_body.size()) +
                             "\r\n\r\n" + ok_body) == 200);
  CHECK(raw_status(port, "GET /api/state HTTP/1.1\r\nHost: [::1]:" + std::to_string(port) + "\r\n\r\n") == 200);
  CHECK(config_of(server)["setpoint"] == 0.25);
}

TEST_CASE("floods: bodies over 64 KiB get 413 however framed, headers are bounded, memory comes back") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  const int port = server.port();
  const long rss_start = rss_kb(server.pid());
  long rss_peak = rss_start;
  auto sample_rss = [&] { rss_peak = std::max(rss_peak, rss_kb(server.pid())); };

  // 40 MiB, chunked: once let through, the whole body was kept (+74 MB).
  {
    RawConnection c(port);
    c.send("POST /api/commands HTTP/1.1\r\n" + host_header(port) +
           "Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n");
    const std::string chunk = "10000\r\n" + std::string(0x10000, ' ') + "\r\n";
    std::size_t sent = 0;
    while (sent < (40u << 20) && c.send(chunk)) sent += 0x10000;
    sample_rss();
    std::string text;
    const int status = c.response(5, &text);
    MESSAGE("chunked flood: answered " << status << " and closed after " << sent / 1024
                                       << " KiB sent (read to 64 KiB, the rest discarded while the answer is read)");
    CHECK(status == 413);
    CHECK(sent < (40u << 20));  // the server ended it before the client was done
  }
  // 40 MiB declared: refused before a byte of it is read.
  {
    std::string text;
    CHECK(raw_status(port, "POST /api/commands HTTP/1.1\r\n" + host_header(port) +
                               "Content-Type: application/json\r\nContent-Length: 41943040\r\n\r\n{", &text) == 413);
  }
  // 8 connections each sending 10 MB of headers at once: once RSS 17 -> 314 MB.
  {
    std::vector<std::thread> threads;
    std::atomic<int> refused{0};
    std::vector<std::size_t> sent(8, 0);
    for (int i = 0; i < 8; ++i) {
      threads.emplace_back([&, i] {
        RawConnection c(port);
        c.send("GET /api/state HTTP/1.1\r\n" + host_header(port));
        const std::string line = "X-Filler: " + std::string(990, 'x') + "\r\n";
        while (sent[i] < 10'000'000 && c.send(line)) sent[i] += line.size();
        if (c.response(5) == 431) ++refused;
      });
    }
    for (int k = 0; k < 20; ++k) {
      sample_rss();
      std::this_thread::sleep_for(std::chrono::milliseconds(25));
    }
    for (auto& t : threads) t.join();
    MESSAGE("header flood: " << refused.load() << " of 8 answered 431; the most any one got to send: "
                             << *std::max_element(sent.begin(), sent.end()) / 1024 << " KiB");
    CHECK(refused.load() == 8);
  }
  // Many small header fields, then a request line of 1 MB.
  {
    std::string many = "GET /api/state HTTP/1.1\r\n" + host_header(port);
    for (int i = 0; i < 150; ++i) many += "X-" + std::to_string(i) + ": 1\r\n";
    CHECK(raw_status(port, many + "\r\n") == 431);
    CHECK(raw_status(port, "GET /" + std::string(1 << 20, 'a') + " HTTP/1.1\r\n" + host_header(port) + "\r\n") == 431);
  }
  // Content-Length that is not a plain number, or two of them.
  for (const std::string length : {"17abc", "+17", "-1", "0x11", "17, 18", " "}) {
    const std::string request = "POST /api/commands HTTP/1.1\r\n" + host_header(port) +
                                "Content-Type: application/json\r\nContent-Length: " + length + "\r\n\r\n{\"setpoint\": 0.3}";
    INFO("Content-Length: " << length);
    CHECK(raw_status(port, request) == 400);
  }
  CHECK(raw_status(port, "POST /api/commands HTTP/1.1\r\n" + host_header(port) +
                             "Content-Type: application/json\r\nContent-Length: 17\r\nContent-Length: 18\r\n\r\n"
                             "{\"setpoint\": 0.3}") == 400);
  CHECK(config_of(server)["setpoint"] == 0.0);

  // 300 connections, each with almost 64 KiB of body, all at once.
  {
    std::vector<std::unique_ptr<RawConnection>> many;
    const std::string big = std::string(60000, ' ') + "{}";
    for (int i = 0; i < 200; ++i) {
      auto c = std::make_unique<RawConnection>(port);
      c->send("POST /api/commands HTTP/1.1\r\n" + host_header(port) + "Content-Type: application/json\r\nContent-Length: " +
              std::to_string(big.size() + 10) + "\r\n\r\n" + big);  // 10 bytes short: the server waits
      many.push_back(std::move(c));
    }
    for (int k = 0; k < 10; ++k) {
      sample_rss();
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
  }
  std::this_thread::sleep_for(std::chrono::seconds(2));
  auto c = server.client();
  CHECK(get_json(*c, "/api/health")["ok"] == true);
  const long rss_end = rss_kb(server.pid());
  auto mb = [](long kb) { return static_cast<double>(kb) / 1024.0; };
  MESSAGE("floods: RSS " << mb(rss_start) << " MB at start, " << mb(rss_peak) << " MB at the peak, " << mb(rss_end)
                         << " MB after");
  if (!under_tsan()) {
    CHECK(rss_peak < 100 * 1024);
    CHECK(rss_end < 40 * 1024);
  }
}

TEST_CASE("storage: an unwritable log folder refuses runs with the reason and changes nothing") {
  std::unique_ptr<Tmpfs> tmpfs;
  std::string dir = make_temp_dir("selftune-ro");
  if (geteuid() == 0) {
    // Root writes through permission bits: a read-only mount is the only read-only folder.
    tmpfs = std::make_unique<Tmpfs>("selftune-ro", "size=1m");
    if (!tmpfs->mounted) {
      MESSAGE("skipped: cannot mount a tmpfs here (" << std::strerror(errno) << ")");
      return;
    }
    dir = tmpfs->path;
    tmpfs->remount_read_only();
  } else {
    chmod(dir.c_str(), 0555);
  }
  ServerProcess server({"--period", "0.01", "--no-realtime"}, dir);
  auto c = server.client();
  const json before = get_json(*c, "/api/config");
  auto res = c->Post("/api/runs", R"({"kind": "step", "to": 1.5, "duration": 2})", "application/json");
  REQUIRE(res);
  MESSAGE("run in a read-only folder: " << res->status << " " << res->body);
  CHECK(res->status == 507);
  CHECK(json::parse(res->body)["error"].get<std::string>().find("Read-only file system") != std::string::npos);
  CHECK(get_json(*c, "/api/config") == before);  // the step's setpoint was not applied
  CHECK(get_json(*c, "/api/runs").empty());
  const json health = get_json(*c, "/api/health");
  CHECK(health["ok"] == true);
  CHECK(health["storage"]["ok"] == false);
  CHECK(c->Post("/api/commands", R"({"setpoint": 0.2})", "application/json")->status == 200);  // the loop is unaffected
  // A preset cannot be saved either: the reason, and no preset appears.
  res = c->Put("/api/presets/fast", R"({"pole_placement": {"wn": 3}})", "application/json");
  REQUIRE(res);
  CHECK(res->status == 507);
  CHECK(json::parse(res->body)["error"].get<std::string>().find("presets not saved: presets.json") != std::string::npos);
  CHECK(get_json(*c, "/api/presets")["presets"].empty());
}

TEST_CASE("storage: a full disk fails the run with the reason, the loop runs on, nothing is torn or reused") {
  if (!can_mount_tmpfs()) {
    MESSAGE("skipped: a full disk is a small tmpfs, which needs root");
    return;
  }
  Tmpfs disk("selftune-full", "size=256k");
  if (!disk.mounted) {
    MESSAGE("skipped: cannot mount a tmpfs here (" << std::strerror(errno) << ")");
    return;
  }
  int id = 0;
  {
    ServerProcess server({"--period", "0.001", "--no-realtime", "--max-overruns", "1000000"}, disk.path);
    auto c = server.client();
    auto res = c->Post("/api/runs", R"({"kind": "record", "duration": 60})", "application/json");
    REQUIRE(res->status == 201);
    id = json::parse(res->body)["id"];
    const json run = [&] {
      json r;
      for (int i = 0; i < 200; ++i) {
        r = get_json(*c, "/api/runs/" + std::to_string(id));
        if (r["state"] != "recording" && r["state"] != "pending") break;
        std::this_thread::sleep_for(std::chrono::milliseconds(50));
      }
      return r;
    }();
    MESSAGE("full disk: run " << run["state"] << ", " << run["failure"] << ", " << run["samples"] << " samples");
    REQUIRE(run["state"] == "failed");
    CHECK(run["failure"].get<std::string>().find("log write: No space left on device") != std::string::npos);
    const std::string log = read_file(disk.path + "/run-" + std::to_string(id) + "-record.csv");
    REQUIRE(!log.empty());
    CHECK(log.back() == '\n');  // cut back to the last whole row
    std::vector<std::string> header;
    const auto rows = csv_rows(log, &header);
    for (const auto& row : rows) REQUIRE(row.size() == header.size());
    CHECK(static_cast<long>(rows.size()) == run["samples"].get<long>());
    // The loop keeps its state and runs on.
    const auto n0 = get_json(*c, "/api/state")["sample"]["n"].get<long>();
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
    const json state = get_json(*c, "/api/state");
    CHECK(state["sample"]["n"].get<long>() > n0 + 100);
    CHECK(state["status"]["health"] == "running");
    // A new run cannot start while the disk is full: refused, nothing changed.
    res = c->Post("/api/runs", R"({"kind": "step", "to": 1, "duration": 1})", "application/json");
    CHECK(res->status == 507);
    CHECK(get_json(*c, "/api/config")["setpoint"] == 0.0);
  }
  // Metadata is whole JSON, never empty; a restart lists the run and takes the next id.
  for (const auto& entry : fs::directory_iterator(disk.path)) {
    if (entry.path().extension() != ".json") continue;
    INFO(entry.path());
    CHECK(json::accept(read_file(entry.path())));
  }
  fs::remove(disk.path + "/run-" + std::to_string(id) + "-record.csv");  // make room
  ServerProcess again({"--period", "0.01", "--no-realtime"}, disk.path);
  auto c = again.client();
  const json runs = get_json(*c, "/api/runs");
  REQUIRE(runs.size() == 1);
  CHECK(runs[0]["id"] == id);
  auto res = c->Post("/api/runs", R"({"kind": "step", "to": 0.2, "duration": 0.2})", "application/json");
  REQUIRE(res->status == 201);
  CHECK(json::parse(res->body)["id"] == id + 1);
}

TEST_CASE("storage: a log deleted during a run fails it, and a deleted folder is made again for the next run") {
  const std::string dir = make_temp_dir("selftune-deleted");
  ServerProcess server({"--period", "0.01", "--no-realtime"}, dir);
  auto c = server.client();
  auto res = c->Post("/api/runs", R"({"kind": "record", "duration": 30})", "application/json");
  REQUIRE(res->status == 201);
  wait_for_state(*c, [](const json& s) { return s["run"].is_object() && s["run"]["state"] == "recording"; }, 3);
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  std::error_code ec;
  for (int i = 0; i < 10 && (fs::remove_all(dir, ec), ec || fs::exists(dir)); ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));  // a metadata file appeared as it went
  }
  REQUIRE_FALSE(fs::exists(dir));
  const json run = [&] {
    json r;
    for (int i = 0; i < 40; ++i) {
      r = get_json(*c, "/api/runs/1");
      if (r["state"] == "failed") break;
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    return r;
  }();
  MESSAGE("log deleted: run " << run["state"] << ": " << run["failure"]);
  CHECK(run["state"] == "failed");
  CHECK(run["failure"].get<std::string>().find("deleted") != std::string::npos);
  res = c->Post("/api/runs", R"({"kind": "step", "to": 0.2, "duration": 0.2})", "application/json");
  REQUIRE(res->status == 201);
  CHECK(json::parse(res->body)["id"] == 2);
  CHECK(fs::exists(dir + "/run-2-step.csv"));
}

TEST_CASE("an interrupted run reports the rows on disk, and ids are never reused after a restart") {
  const std::string dir = make_temp_dir("selftune-interrupted");
  {
    ServerProcess server({"--period", "0.001", "--no-realtime"}, dir);
    auto c = server.client();
    REQUIRE(c->Post("/api/runs", R"({"kind": "record", "duration": 60})", "application/json")->status == 201);
    std::this_thread::sleep_for(std::chrono::milliseconds(1500));
    server.stop(SIGKILL);
  }
  const auto rows = csv_rows(read_file(dir + "/run-1-record.csv"));
  // A metadata file lost (or damaged) leaves its log: still listed, and its id still taken.
  fs::copy_file(dir + "/run-1-record.csv", dir + "/run-7-record.csv");
  {
    std::ofstream damaged(dir + "/run-7.json");
    damaged << "{\"id\": 7, \"kind\": ";
  }
  ServerProcess again({"--period", "0.01", "--no-realtime"}, dir);
  auto c = again.client();
  const json runs = get_json(*c, "/api/runs");
  REQUIRE(runs.size() == 2);
  CHECK(runs[0]["state"] == "interrupted");
  CHECK(runs[0]["samples"].get<std::size_t>() == rows.size());
  CHECK(rows.size() > 500);
  CHECK(runs[1]["id"] == 7);
  CHECK(runs[1]["state"] == "interrupted");
  CHECK(runs[1]["samples"].get<std::size_t>() == rows.size());
  auto res = c->Post("/api/runs", R"({"kind": "step", "to": 0.2, "duration": 0.2})", "application/json");
  REQUIRE(res->status == 201);
  CHECK(json::parse(res->body)["id"] == 8);
}

TEST_CASE("selftune stop and SIGUSR1: mode off at 0 V without HTTP") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  REQUIRE(c->Post("/api/commands", R"({"mode": "pd", "setpoint": 1})", "application/json")->status == 200);
  wait_for_state(*c, [](const json& s) { return s["sample"]["u"] != 0.0; }, 3);
  // --pid: other tests' servers may be running beside this one.
  const auto [status, out] = run_selftune("stop --pid " + std::to_string(server.pid()));
  MESSAGE("selftune stop: " << out);
  CHECK(status == 0);
  CHECK(out.find("mode off, output 0 V") != std::string::npos);
  json state = get_json(*c, "/api/state");
  CHECK(state["status"]["mode"] == "off");
  CHECK(state["sample"]["u"] == 0.0);
  // Latched: what a script had queued cannot restart the motor; an explicit resume can.
  CHECK(state["stopped"]["by"].get<std::string>().find("signal from pid") == 0);
  CHECK(c->Post("/api/commands", R"({"mode": "pd"})", "application/json")->status == 409);
  REQUIRE(c->Post("/api/commands", R"([{"resume": true}, {"mode": "pd"}])", "application/json")->status == 200);
  kill(server.pid(), SIGUSR1);
  state = wait_for_state(*c, [](const json& s) { return s["status"]["mode"] == "off"; }, 2);
  CHECK(state["status"]["mode"] == "off");
  CHECK(state["settings"]["mode"] == "off");

  const auto [refused, why] = run_selftune("stop --pid " + std::to_string(getpid()));
  CHECK(refused == 2);
  CHECK(why.find("not a selftune serve") != std::string::npos);
}

TEST_CASE("small holes: array error index, static symlinks, token and option ranges, tiny zeta") {
  // Symlinks out of the dashboard's folder are not followed.
  const std::string web = make_temp_dir("selftune-web");
  { std::ofstream(web + "/index.html") << "<!doctype html><title>t</title>"; }
  fs::create_symlink("/etc/passwd", web + "/passwd");
  fs::create_directory_symlink("/etc", web + "/etc");
  const std::string secret = make_temp_dir("selftune-secret");
  { std::ofstream(secret + "/key") << "secret"; }
  fs::create_symlink(secret + "/key", web + "/key.txt");
  ServerProcess server({"--period", "0.01", "--no-realtime", "--web-dir", web});
  auto c = server.client();
  CHECK(c->Get("/")->status == 200);
  for (const char* path : {"/passwd", "/etc/passwd", "/key.txt", "/../../etc/passwd", "/%2e%2e/%2e%2e/etc/passwd"}) {
    auto res = c->Get(path);
    INFO(path);
    CHECK((res ? res->status : 0) == 404);
    CHECK((res ? res->body.find("root:") : std::string::npos) == std::string::npos);
  }
  // An array command's error names the element as sent, actions-only elements included.
  auto res = c->Post("/api/commands", R"([{"clear_fault": true}, {"setpoint": "x"}])", "application/json");
  CHECK(res->status == 400);
  CHECK(json::parse(res->body)["field"] == "[1].setpoint");
  res = c->Post("/api/commands", R"([{"setpoint": 1}, {"clear_fault": true}, {"pole_placement": {"zeta": -1}}])",
                "application/json");
  CHECK(json::parse(res->body)["field"] == "[2].pole_placement.zeta");
  for (const char* tiny : {R"({"pole_placement": {"zeta": 5e-324}})", R"({"pole_placement": {"wn": 5e-324}})"}) {
    res = c->Post("/api/commands", tiny, "application/json");
    CHECK(res->status == 400);
  }
  // Start-up refusals.
  for (const char* args : {"--token '   '", "--token 'a b'", "--token short", "--max-stream-clients -1", "--max-stream-clients 0",
                           "--max-stream-clients 100000", "--allowed-host 'bad host'", "--bind nowhere"}) {
    const auto [status, out] = run_selftune_under("timeout 5", std::string("serve --port 0 --no-realtime ") + args);
    INFO(args << ": " << out);
    CHECK(status == 2);
  }
}

TEST_CASE("a crash in any thread writes 0 V through the driver before the process ends") {
  if (under_tsan()) {
    // ThreadSanitizer defers the signal and its own locks are taken inside the handler (which
    // is not async-signal-safe by design: the process is lost anyway): it would hang.
    MESSAGE("skipped under ThreadSanitizer");
    return;
  }
  const std::string dir = make_temp_dir("selftune-crash");
  const std::string command = std::string("(") + SELFTUNE_BINARY + " serve --port 0 --no-realtime --log-dir " + dir +
                              " & pid=$!; sleep 1; kill -SEGV $pid; wait $pid; echo exit=$?) 2>&1";
  FILE* pipe = popen(command.c_str(), "r");
  REQUIRE(pipe != nullptr);
  std::string out;
  char buffer[4096];
  while (std::size_t n = std::fread(buffer, 1, sizeof buffer, pipe)) out.append(buffer, n);
  pclose(pipe);
  MESSAGE("SIGSEGV: " << out);
  CHECK(out.find("fatal signal: output at 0 V") != std::string::npos);
  CHECK(out.find("exit=139") != std::string::npos);  // still dies of the signal, for a core dump
}

TEST_CASE("a STOP is latched: commands a client had queued before it cannot restart the motor") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  REQUIRE(c->Post("/api/commands", R"({"mode": "pd", "setpoint": 1})", "application/json")->status == 200);
  // 100 commands pipelined on one connection: the server reads them one after another, each
  // answered once applied, so most are still waiting when the STOP comes.
  RawConnection pipeline(server.port());
  const std::string body = R"({"mode": "pd", "setpoint": 2})";
  std::string requests;
  for (int i = 0; i < 100; ++i) {
    requests += "POST /api/commands HTTP/1.1\r\n" + host_header(server.port()) +
                "Content-Type: application/json\r\nContent-Length: " + std::to_string(body.size()) + "\r\n\r\n" + body;
  }
  REQUIRE(pipeline.send(requests));
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  httplib::Client stopper("127.0.0.1", server.port());
  auto res = stopper.Post("/api/stop");  // no token, no body
  REQUIRE(res);
  REQUIRE(res->status == 200);
  CHECK(json::parse(res->body)["applied"] == true);
  // For the next 3 s (while the pipeline drains) the motor stays at 0 V.
  const auto t0 = std::chrono::steady_clock::now();
  int samples = 0, moving = 0;
  while (seconds_since(t0) < 3.0) {
    const json state = get_json(*c, "/api/state");
    ++samples;
    if (state["sample"]["u"] != 0.0 || state["settings"]["mode"] != "off") ++moving;
    std::this_thread::sleep_for(std::chrono::milliseconds(30));
  }
  const std::string answers = pipeline.read(5.0);
  std::size_t refused = 0;
  for (std::size_t at = answers.find("HTTP/1.1 409"); at != std::string::npos; at = answers.find("HTTP/1.1 409", at + 1)) {
    ++refused;
  }
  MESSAGE("STOP latched: " << refused << " queued commands refused after it; " << moving << " of " << samples
                           << " states after it showed the motor on");
  CHECK(moving == 0);
  CHECK(refused > 20);
  const json state = get_json(*c, "/api/state");
  CHECK(state["stopped"]["by"] == "api");
  REQUIRE(c->Post("/api/commands", R"({"resume": true})", "application/json")->status == 200);
  CHECK(get_json(*c, "/api/state")["settings"]["mode"] == "off");  // resuming starts nothing
  CHECK(c->Post("/api/commands", R"({"mode": "pd"})", "application/json")->status == 200);
}

TEST_CASE("POST /api/stop needs no token, still refuses a foreign origin, and acts at once at a 1 s period") {
  ServerProcess server({"--period", "1", "--no-realtime", "--token", "s3cret-token"});
  const httplib::Headers auth = {{"Authorization", "Bearer s3cret-token"}};
  auto c = server.client();
  // At rest on the setpoint: the PD at a 1 s period is unstable on this motor (a step diverges
  // rail to rail, and the runaway check faults it), which is not what this test is about.
  REQUIRE(c->Post("/api/commands", auth, R"({"mode": "pd", "setpoint": 0})", "application/json")->status == 200);
  std::this_thread::sleep_for(std::chrono::milliseconds(1500));
  CHECK(raw_status(server.port(), "POST /api/stop HTTP/1.1\r\n" + host_header(server.port()) +
                                      "Origin: http://evil.example\r\nContent-Length: 0\r\n\r\n") == 403);
  // Between two samples: the STOP goes out now, not at the next one a second later.
  std::vector<double> latencies;
  for (int i = 0; i < 5; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    auto res = c->Post("/api/stop");
    latencies.push_back(seconds_since(t0));
    REQUIRE(res->status == 200);
    CHECK(json::parse(res->body)["applied"] == true);
    REQUIRE(c->Post("/api/commands", auth, R"([{"resume": true}, {"mode": "pd"}])", "application/json")->status == 200);
    std::this_thread::sleep_for(std::chrono::milliseconds(200 * i));
  }
  MESSAGE("STOP at a 1 s period: answered in " << quantile(latencies, 0.5) * 1e3 << " ms median, "
                                               << quantile(latencies, 1.0) * 1e3 << " ms at most");
  CHECK(quantile(latencies, 1.0) < 0.3);
}

TEST_CASE("framing a proxy could read differently is refused, and closes the connection") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  const int port = server.port();
  const std::string smuggled = "GET /api/health HTTP/1.1\r\n" + host_header(port) + "\r\n";
  struct Case {
    std::string what, request;
    int status;
  };
  const std::vector<Case> cases = {
      {"an unknown Transfer-Encoding", "POST /api/commands HTTP/1.1\r\n" + host_header(port) +
                                           "Content-Type: application/json\r\nTransfer-Encoding: identity\r\n\r\n" + smuggled, 501},
      {"gzip, chunked", "POST /api/commands HTTP/1.1\r\n" + host_header(port) +
                            "Content-Type: application/json\r\nTransfer-Encoding: gzip, chunked\r\n\r\n0\r\n\r\n" + smuggled, 501},
      {"Content-Length and Transfer-Encoding", "POST /api/commands HTTP/1.1\r\n" + host_header(port) +
                                                   "Content-Type: application/json\r\nContent-Length: 5\r\n"
                                                   "Transfer-Encoding: chunked\r\n\r\n0\r\n\r\n" + smuggled, 400},
      {"two Host headers", "GET /api/state HTTP/1.1\r\n" + host_header(port) + "Host: evil.example\r\n\r\n" + smuggled, 400},
      {"two Origins", "POST /api/commands HTTP/1.1\r\n" + host_header(port) + "Origin: http://127.0.0.1:" +
                          std::to_string(port) + "\r\nOrigin: http://evil.example\r\nContent-Type: application/json\r\n"
                          "Content-Length: 2\r\n\r\n{}" + smuggled, 400},
      {"two Content-Types", "POST /api/commands HTTP/1.1\r\n" + host_header(port) +
                                "Content-Type: application/json\r\nContent-Type: text/plain\r\nContent-Length: 2\r\n\r\n{}" +
                                smuggled, 400},
  };
  for (const auto& k : cases) {
    RawConnection c(port);
    c.send(k.request);
    const std::string answers = c.read(3.0);
    INFO(k.what << ": " << answers.substr(0, 300));
    CHECK(answers.rfind("HTTP/1.1 " + std::to_string(k.status), 0) == 0);
    CHECK(answers.find("HTTP/1.1 200") == std::string::npos);  // the smuggled request was never served
  }
  // Trailers after a chunked body count against the request's bytes (once: 300 MB kept).
  RawConnection c(port);
  c.send("POST /api/commands HTTP/1.1\r\n" + host_header(port) +
         "Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n10\r\n{\"setpoint\":0.1}\r\n0\r\n");
  const std::string line = "X-T: " + std::string(1000, 'a') + "\r\n";
  std::size_t sent = 0;
  while (sent < (50u << 20) && c.send(line)) sent += line.size();
  const long rss = rss_kb(server.pid());
  MESSAGE("chunked trailers: the server closed after " << sent / 1024 << " KiB; RSS " << rss / 1024 << " MB");
  CHECK(sent < (50u << 20));
  if (!under_tsan()) CHECK(rss < 40 * 1024);
  auto client = server.client();
  CHECK(get_json(*client, "/api/config")["setpoint"] == 0.0);
}

TEST_CASE("at the connection cap, idle kept-alive connections go before a fresh one") {
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  std::vector<std::unique_ptr<RawConnection>> idle;
  for (int i = 0; i < 300; ++i) {
    auto c = std::make_unique<RawConnection>(server.port());
    c->send("GET /api/health HTTP/1.1\r\n" + host_header(server.port()) + "\r\n");
    if (c->response(2) == 200) idle.push_back(std::move(c));  // served, now idle and kept alive
  }
  const auto [seconds, applied] = timed_stop(server.port());
  MESSAGE("STOP with " << idle.size() << " idle kept-alive connections open: " << seconds * 1e3 << " ms");
  CHECK(applied);
  CHECK(seconds < 0.5);
}

TEST_CASE("a sample_time in --config keeps to the --period range") {
  const std::string dir = make_temp_dir("selftune-period");
  for (const char* period : {"8", "0.0001"}) {
    std::ofstream(dir + "/config.json") << "{\"sample_time\": " << period << "}";
    const auto [status, out] = run_selftune_under("timeout 5", "serve --port 0 --no-realtime --config " + dir + "/config.json");
    INFO(out);
    CHECK(status == 2);
    CHECK(out.find("sample_time") != std::string::npos);
  }
}

TEST_CASE("a fault that persists through clear_fault latches STOP again, and no resume is taken under a fault") {
  // Found by an adversarial session: clear_fault re-faulted within its own sample, the STOP was
  // not latched again, a resume and a mode were accepted under the fault, and a later
  // clear_fault started the motor with nobody asking.
  ServerProcess server({"--period", "0.01", "--no-realtime"});
  auto c = server.client();
  REQUIRE(c->Post("/api/commands", R"({"mode": "pd", "setpoint": 1})", "application/json")->status == 200);
  REQUIRE(c->Post("/api/commands", R"({"inject": {"sensor": "read_error"}})", "application/json")->status == 200);
  wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "fault" && s["stopped"] != nullptr; }, 3);
  REQUIRE(c->Post("/api/commands", R"({"clear_fault": true})", "application/json")->status == 200);
  std::this_thread::sleep_for(std::chrono::milliseconds(200));
  json state = get_json(*c, "/api/state");
  CHECK(state["status"]["health"] == "fault");  // the sensor still fails
  CHECK(state["stopped"] != nullptr);
  auto resume = c->Post("/api/commands", R"({"resume": true})", "application/json");
  CHECK(resume->status == 409);
  CHECK(resume->body.find("resume refused: the loop is in fault (sensor_read)") != std::string::npos);
  CHECK(c->Post("/api/commands", R"([{"resume": true}, {"mode": "pd"}])", "application/json")->status == 409);
  // Cleared and resumed in one command while the cause persists: the fault comes back and latches again.
  REQUIRE(c->Post("/api/commands", R"([{"clear_fault": true}, {"resume": true}, {"mode": "pd"}])", "application/json")->status ==
          200);
  state = wait_for_state(*c, [](const json& s) { return s["stopped"] != nullptr && s["settings"]["mode"] == "off"; }, 3);
  CHECK(state["status"]["health"] == "fault");
  CHECK(state["sample"]["u"] == 0.0);
  // The cause goes; clearing the fault alone does not start the motor.
  REQUIRE(c->Post("/api/commands", R"([{"inject": {"sensor": "none"}}, {"clear_fault": true}])", "application/json")->status ==
          200);
  state = wait_for_state(*c, [](const json& s) { return s["status"]["health"] == "running"; }, 3);
  std::this_thread::sleep_for(std::chrono::milliseconds(200));
  state = get_json(*c, "/api/state");
  CHECK(state["status"]["mode"] == "off");
  CHECK(state["sample"]["u"] == 0.0);
  CHECK(c->Post("/api/commands", R"({"mode": "pd"})", "application/json")->status == 409);
  CHECK(c->Post("/api/commands", R"([{"resume": true}, {"mode": "pd"}])", "application/json")->status == 200);
}
