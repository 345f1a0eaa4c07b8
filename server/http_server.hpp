#pragma once
// The HTTP layer of `selftune serve`, on Boost.Beast: connections, limits, timeouts, the
// Host / Origin / Content-Type / token checks, routing and static files. No business logic.
//
// Every connection is asynchronous on a small fixed set of I/O threads, so no client holds a
// thread: a slow sender, an idle socket or an open stream costs a socket and a buffer, and a
// STOP on a fresh connection is read and answered while hundreds of them are open. Bounds:
// the whole request (idle time included) must arrive within `request_timeout`; header bytes,
// header fields and body bytes (however framed: Content-Length or chunked) are capped; at the
// connection cap the oldest connection that has not sent a complete request is closed to make
// room, so a flood of idle sockets cannot lock anyone out.

#include <nlohmann/json.hpp>

#include <chrono>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "server/event_source.hpp"

namespace selftune::http {

struct Limits {
  std::size_t max_body_bytes = 64 * 1024;
  std::size_t max_header_bytes = 8 * 1024;  ///< request line and fields together
  std::size_t max_header_fields = 100;
  std::size_t max_connections = 256;
  /// From the end of the previous response (or the accept) to a complete request.
  std::chrono::milliseconds request_timeout{10'000};
  /// For each write of a response; a client that reads nothing for this long is dropped.
  std::chrono::milliseconds write_timeout{10'000};
  /// For each write to a stream client (it stopped reading: drop it, as its queue would).
  std::chrono::milliseconds stream_write_timeout{2'000};
  /// A comment line to an idle stream, so proxies and clients see it alive.
  std::chrono::milliseconds stream_keepalive{1'000};
};

/// Who may use the server (ARCHITECTURE.md: no web page may drive the motor).
struct Access {
  std::string token;                       ///< non-empty: writes need Authorization: Bearer <token>
  std::vector<std::string> allowed_hosts;  ///< extra Host names ("lab.example.org" or "name:port")
};

struct Request {
  std::string method;  ///< as sent, upper case ("GET")
  std::string path;    ///< percent-decoded, without the query
  std::string query;   ///< raw, without '?'
  std::vector<std::pair<std::string, std::string>> headers;
  std::string body;
  std::vector<std::string> params;  ///< the route pattern's capture groups

  /// The first header of that name (case-insensitive), or "".
  [[nodiscard]] std::string header(std::string_view name) const;
  /// A query parameter, percent-decoded, or nullopt.
  [[nodiscard]] std::optional<std::string> query_param(std::string_view name) const;
};

struct Response {
  int status = 200;
  std::string content_type = "application/json";
  std::string body;
  std::vector<std::pair<std::string, std::string>> headers;
  std::optional<std::filesystem::path> file;  ///< the body is this file, streamed from disk

  static Response json(int status, const nlohmann::json& body);
  /// {"error": message, "field": field}
  static Response error(int status, const std::string& message, const std::string& field = "");
};

namespace detail {
class Session;
}

/// Completes one request, once, from any thread: a response, or an event stream. Copies share
/// the request; if the last copy goes without an answer, the client gets a 500.
class Responder {
 public:
  explicit Responder(std::shared_ptr<detail::Session> session);
  void send(Response response) const;
  /// Answers 200 text/event-stream and writes what `source` queues until either side ends.
  void stream(std::shared_ptr<EventSource> source) const;

 private:
  struct State;
  std::shared_ptr<State> state_;
};

/// Runs on an I/O thread and must not block; the Request lives only for the call, so an
/// answer given later must copy what it needs.
using Handler = std::function<void(const Request&, Responder)>;

struct Stats {
  std::uint64_t connections = 0;          ///< open now
  std::uint64_t connections_total = 0;    ///< accepted since start
  std::uint64_t connections_evicted = 0;  ///< closed at the cap to make room
};

class Server {
 public:
  Server(Limits limits, Access access);
  ~Server();
  Server(const Server&) = delete;
  Server& operator=(const Server&) = delete;

  /// `pattern` is an ECMAScript regex for the whole path; its groups become Request::params.
  /// A path that matches some route but not the method gets 405 with Allow. An `open` write
  /// needs neither the token nor a JSON body (the STOP: nobody may be kept from it); the
  /// Host and Origin checks still apply.
  void route(const std::string& method, const std::string& pattern, Handler handler, bool open = false);
  /// Serves the files under `dir` for GET and HEAD of other paths; nothing outside it, symlinks
  /// included.
  void set_static_dir(const std::filesystem::path& dir);

  /// Listens on `address`:`port` (0: any free port); returns the port. Throws std::system_error.
  int listen(const std::string& address, int port);
  /// Serves on `threads` I/O threads until stop().
  void start(int threads);
  /// Closes the listener and every connection at once (no waiting for slow clients); joins.
  void stop();

  [[nodiscard]] Stats stats() const;

  struct Impl;  ///< opaque; public only so that the connections can name it

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace selftune::http
