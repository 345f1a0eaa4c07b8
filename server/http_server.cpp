#include "server/http_server.hpp"

#include <arpa/inet.h>
#include <ifaddrs.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <unistd.h>

#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/strand.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>

#include <algorithm>
#include <atomic>
#include <cctype>
#include <iostream>
#include <list>
#include <mutex>
#include <regex>
#include <thread>
#include <vector>

#include "core/error.hpp"

namespace selftune::http {

namespace beast = boost::beast;
namespace bhttp = boost::beast::http;
namespace websocket = boost::beast::websocket;
namespace net = boost::asio;
using tcp = net::ip::tcp;
using nlohmann::json;
namespace fs = std::filesystem;

namespace {

std::string lower(std::string_view s) {
  std::string out(s);
  for (char& c : out) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return out;
}

bool iequals(std::string_view a, std::string_view b) {
  return a.size() == b.size() && std::equal(a.begin(), a.end(), b.begin(), [](char x, char y) {
           return std::tolower(static_cast<unsigned char>(x)) == std::tolower(static_cast<unsigned char>(y));
         });
}

std::string trim(std::string_view s) {
  const auto first = s.find_first_not_of(" \t");
  if (first == std::string_view::npos) return "";
  const auto last = s.find_last_not_of(" \t");
  return std::string(s.substr(first, last - first + 1));
}

/// Percent-decoding; nullopt for a malformed escape or a NUL byte.
std::optional<std::string> percent_decode(std::string_view in, bool plus_is_space) {
  std::string out;
  out.reserve(in.size());
  for (std::size_t i = 0; i < in.size(); ++i) {
    char c = in[i];
    if (c == '%') {
      if (i + 2 >= in.size() || !std::isxdigit(static_cast<unsigned char>(in[i + 1])) ||
          !std::isxdigit(static_cast<unsigned char>(in[i + 2]))) {
        return std::nullopt;
      }
      c = static_cast<char>(std::stoi(std::string(in.substr(i + 1, 2)), nullptr, 16));
      i += 2;
    } else if (c == '+' && plus_is_space) {
      c = ' ';
    }
    if (c == '\0') return std::nullopt;
    out += c;
  }
  return out;
}

/// A Host header or --allowed-host value: name (lower case, IPv6 without brackets) and port.
struct HostName {
  std::string name;
  std::optional<int> port;
};

std::optional<HostName> parse_host(std::string_view text) {
  HostName out;
  std::string_view rest;
  if (!text.empty() && text.front() == '[') {
    const auto close = text.find(']');
    if (close == std::string_view::npos) return std::nullopt;
    out.name = lower(text.substr(1, close - 1));
    rest = text.substr(close + 1);
  } else {
    const auto colon = text.rfind(':');
    out.name = lower(text.substr(0, colon));
    rest = colon == std::string_view::npos ? std::string_view{} : text.substr(colon);
  }
  if (!rest.empty()) {
    if (rest.front() != ':' || rest.size() < 2 || rest.size() > 6) return std::nullopt;
    int port = 0;
    for (char c : rest.substr(1)) {
      if (c < '0' || c > '9') return std::nullopt;
      port = port * 10 + (c - '0');
    }
    if (port < 1 || port > 65535) return std::nullopt;
    out.port = port;
  }
  if (!out.name.empty() && out.name.back() == '.') out.name.pop_back();
  if (out.name.empty()) return std::nullopt;
  for (char c : out.name) {
    if (!(std::isalnum(static_cast<unsigned char>(c)) || c == '.' || c == '-' || c == ':' || c == '_')) {
      return std::nullopt;
    }
  }
  return out;
}

bool is_loopback_ip(const std::string& name) {
  in_addr v4{};
  if (inet_pton(AF_INET, name.c_str(), &v4) == 1) return (ntohl(v4.s_addr) >> 24) == 127;
  in6_addr v6{};
  if (inet_pton(AF_INET6, name.c_str(), &v6) == 1) return IN6_IS_ADDR_LOOPBACK(&v6);
  return false;
}

bool is_ip_literal(const std::string& name) {
  in_addr v4{};
  in6_addr v6{};
  return inet_pton(AF_INET, name.c_str(), &v4) == 1 || inet_pton(AF_INET6, name.c_str(), &v6) == 1;
}

/// The addresses of this machine's interfaces, as text.
std::vector<std::string> interface_addresses() {
  std::vector<std::string> out;
  ifaddrs* list = nullptr;
  if (getifaddrs(&list) != 0) return out;
  for (ifaddrs* a = list; a != nullptr; a = a->ifa_next) {
    if (a->ifa_addr == nullptr) continue;
    char text[INET6_ADDRSTRLEN] = {};
    if (a->ifa_addr->sa_family == AF_INET) {
      inet_ntop(AF_INET, &reinterpret_cast<sockaddr_in*>(a->ifa_addr)->sin_addr, text, sizeof text);
    } else if (a->ifa_addr->sa_family == AF_INET6) {
      inet_ntop(AF_INET6, &reinterpret_cast<sockaddr_in6*>(a->ifa_addr)->sin6_addr, text, sizeof text);
    } else {
      continue;
    }
    out.push_back(lower(text));
  }
  freeifaddrs(list);
  return out;
}

/// The canonical text of an IP literal (so "0:0::1" and "::1" compare equal), or the name.
std::string canonical_ip(const std::string& name) {
  char text[INET6_ADDRSTRLEN] = {};
  in_addr v4{};
  in6_addr v6{};
  if (inet_pton(AF_INET, name.c_str(), &v4) == 1) return inet_ntop(AF_INET, &v4, text, sizeof text);
  if (inet_pton(AF_INET6, name.c_str(), &v6) == 1) return inet_ntop(AF_INET6, &v6, text, sizeof text);
  return name;
}

/// Which Host headers name this server. DNS rebinding makes a foreign name resolve to this
/// machine; the browser still sends that foreign name, so it is refused here.
class HostCheck {
 public:
  void configure(const std::string& bind_address, int port, const std::vector<std::string>& allowed) {
    port_ = port;
    bound_ = canonical_ip(lower(bind_address));
    wildcard_ = bound_ == "0.0.0.0" || bound_ == "::";
    for (const auto& entry : allowed) {
      const auto parsed = parse_host(entry);
      if (!parsed) throw InputError("--allowed-host", "--allowed-host \"" + entry + "\" is not a host name[:port]");
      allowed_.push_back(*parsed);
    }
    char name[256] = {};
    if (gethostname(name, sizeof name - 1) == 0) hostname_ = lower(name);
    addresses_ = interface_addresses();
    refreshed_ = std::chrono::steady_clock::now();
  }

  [[nodiscard]] bool allows(const std::string& header) {
    const auto host = parse_host(header);
    if (!host) return false;
    for (const auto& a : allowed_) {
      if (a.name == host->name && (!a.port || a.port == host->port)) return true;
    }
    // The name is what rebinding forges; a port, when given, must be ours (none: as sent by
    // a hand-written client, harmless).
    if (host->port && *host->port != port_) return false;
    const std::string name = canonical_ip(host->name);
    if (name == "localhost" || is_loopback_ip(name) || name == bound_) return true;
    if (!wildcard_) return false;
    if (!hostname_.empty() && (name == hostname_ || name == hostname_ + ".local")) return true;
    if (!is_ip_literal(name)) return false;
    std::lock_guard lock(mutex_);
    auto known = [&] { return std::find(addresses_.begin(), addresses_.end(), name) != addresses_.end(); };
    if (known()) return true;
    // An address added since the last look (DHCP): look again, at most once a second.
    const auto now = std::chrono::steady_clock::now();
    if (now - refreshed_ < std::chrono::seconds(1)) return false;
    refreshed_ = now;
    addresses_ = interface_addresses();
    return known();
  }

 private:
  int port_ = 0;
  std::string bound_;
  bool wildcard_ = false;
  std::vector<HostName> allowed_;
  std::string hostname_;
  std::mutex mutex_;  ///< addresses_ and refreshed_ (a leaf)
  std::vector<std::string> addresses_;
  std::chrono::steady_clock::time_point refreshed_;
};

bool is_write(std::string_view method) {
  return method == "POST" || method == "PATCH" || method == "PUT" || method == "DELETE";
}

/// Compares in time independent of where the strings differ.
bool constant_time_equal(const std::string& a, const std::string& b) {
  unsigned char diff = a.size() == b.size() ? 0 : 1;
  for (std::size_t i = 0; i < a.size(); ++i) diff |= static_cast<unsigned char>(a[i] ^ b[i % std::max<std::size_t>(1, b.size())]);
  return diff == 0;
}

std::string content_type_for(const fs::path& path) {
  const std::string ext = lower(path.extension().string());
  if (ext == ".html" || ext == ".htm") return "text/html; charset=utf-8";
  if (ext == ".js" || ext == ".mjs") return "text/javascript; charset=utf-8";
  if (ext == ".css") return "text/css; charset=utf-8";
  if (ext == ".json" || ext == ".map") return "application/json";
  if (ext == ".svg") return "image/svg+xml";
  if (ext == ".png") return "image/png";
  if (ext == ".ico") return "image/x-icon";
  if (ext == ".txt" || ext == ".md") return "text/plain; charset=utf-8";
  if (ext == ".csv") return "text/csv";
  if (ext == ".woff2") return "font/woff2";
  return "application/octet-stream";
}

struct Route {
  std::string method;
  std::regex pattern;
  Handler handler;
  bool open = false;
};

}  // namespace

std::string Request::header(std::string_view name) const {
  for (const auto& [key, value] : headers) {
    if (iequals(key, name)) return value;
  }
  return "";
}

std::optional<std::string> Request::query_param(std::string_view name) const {
  std::string_view rest = query;
  while (!rest.empty()) {
    const auto amp = rest.find('&');
    const std::string_view part = rest.substr(0, amp);
    const auto eq = part.find('=');
    const auto key = percent_decode(part.substr(0, eq), true);
    if (key && *key == name) {
      if (eq == std::string_view::npos) return std::string();
      return percent_decode(part.substr(eq + 1), true);
    }
    if (amp == std::string_view::npos) break;
    rest = rest.substr(amp + 1);
  }
  return std::nullopt;
}

Response Response::json(int status, const nlohmann::json& body) {
  Response r;
  r.status = status;
  // Replace invalid UTF-8 (an error message may quote the client's bytes) instead of throwing.
  r.body = body.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
  return r;
}

Response Response::error(int status, const std::string& message, const std::string& field) {
  return json(status, {{"error", message}, {"field", field}});
}

// ---------------------------------------------------------------------------------------------

struct Server::Impl {
  Limits limits;
  Access access;
  HostCheck hosts;
  std::vector<Route> routes;
  std::optional<fs::path> static_dir;  ///< canonical

  std::mutex sessions_mutex;  ///< the registry below (a leaf: nothing is called holding it)
  std::list<std::weak_ptr<detail::Session>> sessions;
  std::atomic<std::uint64_t> open{0}, total{0}, evicted{0};
  std::atomic<bool> stopping{false};
  std::vector<std::thread> threads;

  // Destroyed first (reverse order), while everything the connections use still exists.
  net::io_context ioc;
  tcp::acceptor acceptor{ioc};
  net::steady_timer accept_retry{ioc};

  Impl(Limits l, Access a) : limits(l), access(std::move(a)) {}

  void accept();
  void evict_one();
  std::optional<Response> refuse(const bhttp::request_parser<bhttp::string_body>& parser);
  void dispatch(Request& request, const Responder& responder, bool head);
  Response serve_static(const Request& request) const;
};

namespace detail {

class Session : public std::enable_shared_from_this<Session> {
 public:
  Session(tcp::socket socket, Server::Impl& server)
      : stream_(std::move(socket)),
        server_(server),
        buffer_(server.limits.max_header_bytes + server.limits.max_body_bytes + 16 * 1024),
        waiting_since_(now_ns()),
        timer_(stream_.get_executor()),
        write_timer_(stream_.get_executor()) {}

  ~Session() {
    if (source_) source_->closed(stream_stalled_);
    std::lock_guard lock(server_.sessions_mutex);
    server_.sessions.erase(registered_);
    --server_.open;
  }

  void start(std::list<std::weak_ptr<Session>>::iterator registered) {
    registered_ = registered;
    net::dispatch(stream_.get_executor(), [self = shared_from_this()] { self->read_request(); });
  }

  /// Evictable: idle, or still receiving a request. Nanoseconds since it began waiting.
  [[nodiscard]] std::int64_t waiting_since() const { return waiting_since_.load(); }

  /// Chooses this connection to be closed at the cap; false if another eviction chose it.
  bool mark_evicted() {
    if (evicted_.exchange(true)) return false;
    waiting_since_ = std::numeric_limits<std::int64_t>::max();
    return true;
  }

  /// Posts a close onto this connection's strand.
  void close_soon() {
    net::post(timer_.get_executor(), [self = shared_from_this()] { self->close(); });
  }

  // From Responder, on any thread.
  void post_response(Response response) {
    net::post(timer_.get_executor(),
              [self = shared_from_this(), r = std::move(response)]() mutable { self->write_response(std::move(r)); });
  }
  void post_stream(std::shared_ptr<EventSource> source) {
    net::post(timer_.get_executor(), [self = shared_from_this(), s = std::move(source)]() mutable {
      self->start_stream(std::move(s));
    });
  }

 private:
  static std::int64_t now_ns() {
    return std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now().time_since_epoch())
        .count();
  }

  void read_request() {
    upgrade_.reset();
    parser_.emplace();
    parser_->header_limit(static_cast<std::uint32_t>(server_.limits.max_header_bytes));
    parser_->body_limit(server_.limits.max_body_bytes);
    // At the cap the oldest waiting connection goes first, and an idle kept-alive one before
    // any that has not completed a request yet: a fresh connection (perhaps a STOP whose
    // bytes wait behind a busy server) is the last to go.
    if (!evicted_) waiting_since_ = now_ns() - (served_ ? kIdleFirst : 0);
    stream_.expires_after(server_.limits.request_timeout);
    bhttp::async_read_header(stream_, buffer_, *parser_,
                             [self = shared_from_this()](beast::error_code ec, std::size_t) { self->on_header(ec); });
  }

  /// Answers a request that could not be read, and closes.
  void refuse_unread(beast::error_code ec) {
    if (ec == bhttp::error::end_of_stream || ec == beast::error::timeout || ec == net::error::operation_aborted ||
        ec == net::error::connection_reset || ec == net::error::eof) {
      return close();
    }
    keep_alive_ = false;
    version_ = 11;
    if (ec == bhttp::error::body_limit) {
      return write_response(Response::error(
          413, "request body over " + std::to_string(server_.limits.max_body_bytes) + " bytes"));
    }
    if (ec == bhttp::error::buffer_overflow || ec == net::error::no_buffer_space) {
      return write_response(Response::error(
          413, "request over " + std::to_string(server_.limits.max_header_bytes + server_.limits.max_body_bytes) +
                   " bytes in all (header, body, chunk framing and trailers)"));
    }
    if (ec == bhttp::error::header_limit) {
      return write_response(Response::error(
          431, "request header over " + std::to_string(server_.limits.max_header_bytes) + " bytes"));
    }
    write_response(Response::error(400, "malformed HTTP request: " + ec.message()));
  }

  void on_header(beast::error_code ec) {
    if (ec) return refuse_unread(ec);
    const auto& header = parser_->get();
    version_ = header.version();
    keep_alive_ = header.keep_alive();
    if (auto refusal = server_.refuse(*parser_)) {
      // Closed after the answer: an unread body cannot be skipped, and after a framing the
      // server refused, where the next request starts is exactly what it does not know.
      keep_alive_ = false;
      return write_response(std::move(*refusal));
    }
    if (parser_->is_done()) return on_body({});
    if (iequals(std::string(header[bhttp::field::expect]), "100-continue")) {
      static const std::string kContinue = "HTTP/1.1 100 Continue\r\n\r\n";
      net::async_write(stream_, net::buffer(kContinue), [self = shared_from_this()](beast::error_code e, std::size_t) {
        if (e) return self->close();
        self->read_body();
      });
      return;
    }
    read_body();
  }

  void read_body() {
    bhttp::async_read(stream_, buffer_, *parser_,
                      [self = shared_from_this()](beast::error_code ec, std::size_t) { self->on_body(ec); });
  }

  void on_body(beast::error_code ec) {
    if (ec) return refuse_unread(ec);
    stream_.expires_never();
    waiting_since_ = std::numeric_limits<std::int64_t>::max();  // busy: not evictable
    served_ = true;
    auto message = parser_->release();
    keep_alive_ = message.keep_alive();
    if (websocket::is_upgrade(message)) upgrade_ = message;  // used only if the route streams
    Request request;
    request.method = std::string(message.method_string());
    const std::string target(message.target());
    const auto question = target.find('?');
    const auto path = percent_decode(std::string_view(target).substr(0, question), false);
    if (target.empty() || target.front() != '/' || !path) {
      return write_response(Response::error(400, "bad request target: " + target));
    }
    request.path = *path;
    if (question != std::string::npos) request.query = target.substr(question + 1);
    for (const auto& field : message) request.headers.emplace_back(std::string(field.name_string()), std::string(field.value()));
    request.body = std::move(message.body());
    head_ = request.method == "HEAD";
    try {
      server_.dispatch(request, Responder(shared_from_this()), head_);
    } catch (const std::exception& e) {
      // Handlers map their own errors; anything left is a bug, answered rather than fatal.
      Responder(shared_from_this()).send(Response::error(500, std::string("internal error: ") + e.what()));
    }
  }

  static void common_headers(bhttp::fields& h) {
    // Never framed (clickjacking would let a foreign page click STOP's neighbours), never
    // sniffed into another type, no referrer leaking the token-bearing dashboard's address.
    h.set("X-Frame-Options", "DENY");
    h.set("Content-Security-Policy", "frame-ancestors 'none'");
    h.set("X-Content-Type-Options", "nosniff");
    h.set("Referrer-Policy", "no-referrer");
  }

  void write_response(Response response) {
    if (response.file) {
      auto message = std::make_shared<bhttp::response<bhttp::file_body>>();
      beast::error_code ec;
      message->body().open(response.file->c_str(), beast::file_mode::scan, ec);
      if (ec) return write_response(Response::error(404, "cannot open " + response.file->filename().string()));
      message->result(static_cast<unsigned>(response.status));
      message->version(version_);
      fill(*message, response);
      message->prepare_payload();
      if (head_) return write_head(*message, message->payload_size().value_or(0));
      return write_message(message);
    }
    auto message = std::make_shared<bhttp::response<bhttp::string_body>>();
    message->result(static_cast<unsigned>(response.status));
    message->version(version_);
    fill(*message, response);
    const std::size_t size = response.body.size();
    message->body() = std::move(response.body);
    message->prepare_payload();
    if (head_) return write_head(*message, size);
    write_message(message);
  }

  template <typename Message>
  void fill(Message& message, const Response& response) {
    message.set(bhttp::field::server, "selftune");
    message.set(bhttp::field::content_type, response.content_type);
    common_headers(message.base());
    if (response.content_type.rfind("application/json", 0) == 0) message.set(bhttp::field::cache_control, "no-store");
    for (const auto& [key, value] : response.headers) message.set(key, value);
    message.keep_alive(keep_alive_);
  }

  template <typename Message>
  void write_head(const Message& full, std::size_t size) {
    auto head = std::make_shared<bhttp::response<bhttp::empty_body>>(full.base());
    head->content_length(size);
    write_message(head);
  }

  template <typename Body>
  void write_message(std::shared_ptr<bhttp::response<Body>> message) {
    auto serializer = std::make_shared<bhttp::response_serializer<Body>>(*message);
    write_some(std::move(message), std::move(serializer));
  }

  template <typename Body>
  void write_some(std::shared_ptr<bhttp::response<Body>> message, std::shared_ptr<bhttp::response_serializer<Body>> sr) {
    // Per write, not per response: a long log download to a slow but reading client goes on.
    stream_.expires_after(server_.limits.write_timeout);
    bhttp::async_write_some(stream_, *sr, [self = shared_from_this(), message, sr](beast::error_code ec, std::size_t) {
      if (ec) return self->close();
      if (!sr->is_done()) return self->write_some(message, sr);
      self->stream_.expires_never();
      if (message->keep_alive()) return self->read_request();
      self->linger();
    });
  }

  /// Ends a connection whose request body may still be arriving: stop sending, discard what
  /// comes for up to a second or 1 MiB, close. Closing at once would reset the connection
  /// and could destroy the error response before the client reads it.
  void linger() {
    beast::error_code ec;
    stream_.socket().shutdown(tcp::socket::shutdown_send, ec);
    stream_.expires_after(std::chrono::seconds(1));
    discard_.resize(16384);
    discarded_ = 0;
    linger_more();
  }
  void linger_more() {
    stream_.async_read_some(net::buffer(discard_), [self = shared_from_this()](beast::error_code e, std::size_t n) {
      self->discarded_ += n;
      if (e || self->discarded_ > (1u << 20)) return self->close();
      self->linger_more();
    });
  }

  void close() {
    beast::error_code ec;
    timer_.cancel();
    write_timer_.cancel();
    auto& socket = ws_ ? beast::get_lowest_layer(*ws_).socket() : stream_.socket();
    socket.shutdown(tcp::socket::shutdown_both, ec);
    socket.close(ec);
  }

  // ---- The live stream: Server-Sent Events, or a WebSocket when the request asks to upgrade ----
  //
  // A browser allows six HTTP/1.1 connections per host, shared by its tabs: six dashboards on
  // EventSource would leave none for a STOP. WebSockets are not counted in that pool, so the
  // dashboard streams over one; curl and scripts keep the plain SSE of the same URL.

  void start_stream(std::shared_ptr<EventSource> source) {
    source_ = std::move(source);
    if (upgrade_) return accept_websocket();
    chunked_ = version_ >= 11;
    auto header = std::make_shared<bhttp::response<bhttp::empty_body>>(bhttp::status::ok, version_);
    header->set(bhttp::field::server, "selftune");
    header->set(bhttp::field::content_type, "text/event-stream");
    header->set(bhttp::field::cache_control, "no-store");
    header->set("X-Accel-Buffering", "no");  // nginx: pass events on at once
    common_headers(header->base());
    if (chunked_) {
      header->chunked(true);
    } else {
      header->keep_alive(false);  // HTTP/1.0: the body ends with the connection
    }
    auto serializer = std::make_shared<bhttp::response_serializer<bhttp::empty_body>>(*header);
    arm_write_timer();
    bhttp::async_write_header(stream_, *serializer,
                              [self = shared_from_this(), header, serializer](beast::error_code ec, std::size_t) {
                                self->write_timer_.cancel();
                                if (ec) return self->end_stream(false);
                                self->watch_peer();
                                self->begin_events();
                              });
  }

  void accept_websocket() {
    stream_.expires_never();  // the WebSocket's own timeouts apply from here
    ws_.emplace(std::move(stream_));
    auto timeouts = websocket::stream_base::timeout::suggested(beast::role_type::server);
    timeouts.handshake_timeout = std::chrono::seconds(5);
    timeouts.idle_timeout = std::chrono::seconds(10);  // then a ping; no pong for as long: closed
    ws_->set_option(timeouts);
    ws_->read_message_max(4096);  // the client has nothing to say
    ws_->set_option(websocket::stream_base::decorator([](websocket::response_type& res) {
      res.set(bhttp::field::server, "selftune");
      common_headers(res.base());
    }));
    ws_->async_accept(*upgrade_, [self = shared_from_this()](beast::error_code ec) {
      self->upgrade_.reset();
      if (ec) return self->end_stream(false);
      self->ws_->text(true);
      self->watch_peer();
      self->begin_events();
    });
  }

  void begin_events() {
    std::weak_ptr<Session> weak = shared_from_this();
    source_->set_wake([weak] {
      if (auto s = weak.lock()) s->wake();
    });
    pump();
  }

  /// A read that completes only when the client closes (or misbehaves): a vanished client is
  /// noticed at once, not at the next failed write. On a WebSocket it also answers pings and
  /// the closing handshake.
  void watch_peer() {
    auto on_read = [self = shared_from_this()](beast::error_code ec, std::size_t) {
      // Aborted: this side closed it (a write timed out, or shutdown), and said why already.
      if (ec == net::error::operation_aborted) return;
      if (ec) return self->end_stream(false);  // the client left: not a slow client
      self->read_buffer_.clear();
      self->watch_peer();
    };
    if (ws_) {
      ws_->async_read(read_buffer_, std::move(on_read));
    } else {
      discard_.resize(512);
      stream_.socket().async_read_some(net::buffer(discard_), std::move(on_read));
    }
  }

  void wake() {
    if (wake_pending_.exchange(true)) return;
    net::post(timer_.get_executor(), [self = shared_from_this()] {
      self->wake_pending_ = false;
      if (!self->writing_ && !self->stream_ended_) {
        self->timer_.cancel();
        self->pump();
      }
    });
  }

  void pump() {
    if (stream_ended_ || writing_) return;
    events_.clear();
    if (!source_->take(events_)) return end_stream(false);
    if (events_.empty()) {
      if (ws_) return;  // the WebSocket pings by itself
      timer_.expires_after(server_.limits.stream_keepalive);
      timer_.async_wait([self = shared_from_this()](beast::error_code ec) {
        if (ec || self->stream_ended_ || self->writing_) return;
        self->pending_ = ": keepalive\n\n";
        self->write_pending();
      });
      return;
    }
    next_event_ = 0;
    if (ws_) return write_next_message();
    write_sse_slice();
  }

  /// The next events, up to kSliceBytes of them (at least one), each write with its own
  /// timeout: a history of megabytes is a minute's download on a slow link, and a client that
  /// takes it at 128 kB/s or more keeps up. The events' own text, not a copy: shared by every client.
  void write_sse_slice() {
    static constexpr std::size_t kSliceBytes = 256 * 1024;
    buffers_.clear();
    std::size_t bytes = 0;
    while (next_event_ < events_.size() && (buffers_.empty() || bytes < kSliceBytes)) {
      const auto& e = events_[next_event_++];
      buffers_.emplace_back(e->sse.data(), e->sse.size());
      bytes += e->sse.size();
    }
    write_buffers();
  }

  void write_buffers() {
    writing_ = true;
    arm_write_timer();
    auto done = [self = shared_from_this()](beast::error_code ec, std::size_t) { self->written(ec); };
    if (chunked_) {
      net::async_write(stream_, bhttp::make_chunk(buffers_), std::move(done));
    } else {
      net::async_write(stream_, buffers_, std::move(done));
    }
  }

  /// A client that takes longer than this to accept one write has stopped reading: dropped.
  void arm_write_timer() {
    write_timer_.expires_after(server_.limits.stream_write_timeout);
    write_timer_.async_wait([self = shared_from_this()](beast::error_code ec) {
      if (!ec) self->end_stream(true);
    });
  }

  void write_pending() {
    writing_ = true;
    arm_write_timer();
    auto done = [self = shared_from_this()](beast::error_code ec, std::size_t) { self->written(ec); };
    if (chunked_) {
      net::async_write(stream_, bhttp::make_chunk(net::buffer(pending_)), std::move(done));
    } else {
      net::async_write(stream_, net::buffer(pending_), std::move(done));
    }
  }

  void write_next_message() {
    if (next_event_ == events_.size()) return pump();
    writing_ = true;
    arm_write_timer();
    const std::string& text = events_[next_event_++]->json;
    ws_->async_write(net::buffer(text), [self = shared_from_this()](beast::error_code ec, std::size_t) {
      self->written(ec);
    });
  }

  void written(beast::error_code ec) {
    writing_ = false;
    write_timer_.cancel();
    if (ec) return end_stream(false);  // reset by the peer: it left (a timeout ended it already)
    if (next_event_ < events_.size()) return ws_ ? write_next_message() : write_sse_slice();
    pump();
  }

  void end_stream(bool failed) {
    if (stream_ended_) return;
    stream_ended_ = true;
    stream_stalled_ = failed;
    close();
  }

  beast::tcp_stream stream_;
  Server::Impl& server_;
  /// Bounded: everything of one request in flight, trailers of a chunked body included
  /// (which the parser would otherwise gather without limit before parsing them).
  beast::flat_buffer buffer_;
  std::optional<bhttp::request_parser<bhttp::string_body>> parser_;
  std::list<std::weak_ptr<Session>>::iterator registered_;
  std::atomic<std::int64_t> waiting_since_;
  std::atomic<bool> evicted_{false};
  bool served_ = false;  ///< a request was read on this connection
  static constexpr std::int64_t kIdleFirst = std::int64_t{1} << 50;  ///< ns, about 13 days
  unsigned version_ = 11;
  bool keep_alive_ = true;
  bool head_ = false;
  std::string discard_;
  std::size_t discarded_ = 0;

  std::optional<bhttp::request<bhttp::string_body>> upgrade_;  ///< a WebSocket handshake to answer
  std::optional<websocket::stream<beast::tcp_stream>> ws_;
  beast::flat_buffer read_buffer_;
  std::shared_ptr<EventSource> source_;
  net::steady_timer timer_;        ///< the SSE keepalive
  net::steady_timer write_timer_;  ///< a stream write that takes too long
  std::vector<EventSource::Event> events_;
  std::size_t next_event_ = 0;
  std::string pending_;
  std::vector<net::const_buffer> buffers_;  ///< into events_, while an SSE write is in flight
  std::atomic<bool> wake_pending_{false};
  bool writing_ = false;
  bool chunked_ = true;
  bool stream_ended_ = false;
  bool stream_stalled_ = false;
};

}  // namespace detail

/// Shared by the copies of one Responder; the last one to go answers a request nobody did.
struct Responder::State {
  std::shared_ptr<detail::Session> session;
  std::atomic<bool> done{false};
  ~State() {
    if (!done.exchange(true)) session->post_response(Response::error(500, "internal error: the request was never answered"));
  }
};

Responder::Responder(std::shared_ptr<detail::Session> session) : state_(std::make_shared<State>()) {
  state_->session = std::move(session);
}

void Responder::send(Response response) const {
  if (state_->done.exchange(true)) return;
  state_->session->post_response(std::move(response));
}

void Responder::stream(std::shared_ptr<EventSource> source) const {
  if (state_->done.exchange(true)) {
    source->closed(false);
    return;
  }
  state_->session->post_stream(std::move(source));
}

// ---------------------------------------------------------------------------------------------

void Server::Impl::accept() {
  acceptor.async_accept(net::make_strand(ioc), [this](beast::error_code ec, tcp::socket socket) {
    if (stopping) return;
    if (ec) {
      // Out of descriptors (EMFILE) and the like: try again shortly instead of spinning.
      accept_retry.expires_after(std::chrono::milliseconds(100));
      accept_retry.async_wait([this](beast::error_code) {
        if (!stopping) accept();
      });
      return;
    }
    socket.set_option(tcp::no_delay(true), ec);  // a response is one write: no Nagle delay
    if (open >= limits.max_connections) evict_one();
    ++open;
    ++total;
    auto session = std::make_shared<detail::Session>(std::move(socket), *this);
    std::list<std::weak_ptr<detail::Session>>::iterator it;
    {
      std::lock_guard lock(sessions_mutex);
      it = sessions.insert(sessions.end(), session);
    }
    session->start(it);
    accept();
  });
}

void Server::Impl::evict_one() {
  // Declared before the lock, so released after it: dropping the last reference to a session
  // that closed meanwhile runs ~Session, which takes sessions_mutex itself (a self-deadlock
  // that froze the whole server, seen under load at the connection cap).
  std::vector<std::shared_ptr<detail::Session>> alive;
  detail::Session* victim = nullptr;
  {
    std::lock_guard lock(sessions_mutex);
    alive.reserve(sessions.size());
    std::int64_t oldest = std::numeric_limits<std::int64_t>::max();
    for (const auto& weak : sessions) {
      auto s = weak.lock();
      if (!s) continue;
      if (s->waiting_since() < oldest) {
        oldest = s->waiting_since();
        victim = s.get();
      }
      alive.push_back(std::move(s));
    }
    // Marked under the lock, so the next accept chooses another one.
    if (victim && !victim->mark_evicted()) victim = nullptr;
  }
  if (victim) {
    ++evicted;
    victim->close_soon();
  }
}

std::optional<Response> Server::Impl::refuse(const bhttp::request_parser<bhttp::string_body>& parser) {
  const auto& header = parser.get();
  const std::size_t fields = static_cast<std::size_t>(std::distance(header.begin(), header.end()));
  if (fields > limits.max_header_fields) {
    return Response::error(431, "too many header fields (" + std::to_string(fields) + ", at most " +
                                    std::to_string(limits.max_header_fields) + ")");
  }
  // Framing a proxy in front could read differently: refused rather than guessed. Beast
  // ignores a Transfer-Encoding it does not know, and takes the first of repeated fields.
  for (const bhttp::field once : {bhttp::field::host, bhttp::field::content_length, bhttp::field::transfer_encoding,
                                  bhttp::field::content_type, bhttp::field::authorization, bhttp::field::origin}) {
    if (header.count(once) > 1) {
      return Response::error(400, "the " + std::string(bhttp::to_string(once)) + " header is repeated");
    }
  }
  if (header.count(bhttp::field::transfer_encoding) == 1 &&
      !iequals(trim(std::string(header[bhttp::field::transfer_encoding])), "chunked")) {
    return Response::error(501, "Transfer-Encoding \"" + std::string(header[bhttp::field::transfer_encoding]) +
                                    "\" is not supported: send Content-Length, or chunked alone");
  }
  if (header.count(bhttp::field::transfer_encoding) == 1 && header.count(bhttp::field::content_length) == 1) {
    return Response::error(400, "both Content-Length and Transfer-Encoding: a request has one framing");
  }
  if (header.count(bhttp::field::content_length) == 1) {
    const std::string length(header[bhttp::field::content_length]);
    if (length.empty() || length.find_first_not_of("0123456789") != std::string::npos) {
      return Response::error(400, "Content-Length \"" + length + "\" is not a plain number");
    }
  }
  const std::string host(header[bhttp::field::host]);
  if (host.empty()) return Response::error(400, "the Host header is missing");
  if (!hosts.allows(host)) {
    return Response::error(403, "Host \"" + host + "\" does not name this server (DNS rebinding?); behind a proxy, "
                                "start the server with --allowed-host NAME");
  }
  const std::string origin(header[bhttp::field::origin]);
  if (!origin.empty()) {
    // Same origin only: the dashboard's own pages. A foreign page's requests carry its origin.
    const bool same = iequals(origin, "http://" + host) || iequals(origin, "https://" + host);
    if (!same) return Response::error(403, "cross-origin request from " + origin + " refused");
  }
  const std::string method(header.method_string());
  if (!is_write(method)) return std::nullopt;
  // A write to no route is answered 404 or 405 by dispatch, which names what would work.
  const auto target = std::string(header.target());
  const auto path = percent_decode(std::string_view(target).substr(0, target.find('?')), false);
  const auto route = !path ? routes.end() : std::find_if(routes.begin(), routes.end(), [&](const Route& r) {
    return r.method == method && std::regex_match(*path, r.pattern);
  });
  if (route == routes.end() || route->open) return std::nullopt;
  if (!access.token.empty()) {
    const std::string authorization(header[bhttp::field::authorization]);
    if (authorization.empty()) {
      Response r = Response::error(401, "this endpoint needs Authorization: Bearer <token> (the server's --token)");
      r.headers.emplace_back("WWW-Authenticate", "Bearer");
      return r;
    }
    const bool bearer = authorization.size() > 7 && iequals(authorization.substr(0, 7), "Bearer ");
    if (!bearer || !constant_time_equal(trim(authorization.substr(7)), access.token)) {
      Response r = Response::error(401, "the token is wrong");
      r.headers.emplace_back("WWW-Authenticate", "Bearer error=\"invalid_token\"");
      return r;
    }
  }
  // A cross-site page can send text/plain or a form without asking; application/json needs a
  // CORS preflight, which this server never grants. A DELETE needs a preflight whatever its
  // type, and has no body to read: `curl -X DELETE` needs no header.
  if (method == "DELETE" && header[bhttp::field::content_length].empty() && header[bhttp::field::transfer_encoding].empty()) {
    return std::nullopt;
  }
  const std::string type = lower(trim(std::string(header[bhttp::field::content_type]).substr(
      0, std::string(header[bhttp::field::content_type]).find(';'))));
  if (type != "application/json") {
    return Response::error(415, "a write needs Content-Type: application/json" +
                                    (type.empty() ? std::string() : ", not " + type));
  }
  return std::nullopt;
}

void Server::Impl::dispatch(Request& request, const Responder& responder, bool head) {
  const std::string method = head ? "GET" : request.method;
  std::vector<std::string> allowed;
  for (const auto& route : routes) {
    std::smatch match;
    if (!std::regex_match(request.path, match, route.pattern)) continue;
    if (route.method != method) {
      allowed.push_back(route.method);
      continue;
    }
    for (std::size_t i = 1; i < match.size(); ++i) request.params.push_back(match[i].str());
    route.handler(request, responder);
    return;
  }
  const bool api = request.path.rfind("/api/", 0) == 0 || request.path == "/api" || request.path == "/metrics";
  if (allowed.empty() && !api && static_dir && (method == "GET" || request.method == "OPTIONS")) {
    if (request.method == "OPTIONS") allowed = {"GET"};
    else return responder.send(serve_static(request));
  }
  if (allowed.empty()) {
    return responder.send(Response::error(404, "no such endpoint: " + request.method + " " + request.path));
  }
  if (std::find(allowed.begin(), allowed.end(), "GET") != allowed.end()) allowed.push_back("HEAD");
  std::string allow;
  for (const auto& m : allowed) allow += (allow.empty() ? "" : ", ") + m;
  if (request.method == "OPTIONS") {
    // No CORS headers: a browser's preflight for a foreign page fails here.
    Response r;
    r.status = 204;
    r.content_type = "text/plain";
    r.headers.emplace_back("Allow", allow);
    return responder.send(std::move(r));
  }
  Response r = Response::error(405, request.method + " is not allowed on " + request.path + "; use " + allow);
  r.headers.emplace_back("Allow", allow);
  responder.send(std::move(r));
}

Response Server::Impl::serve_static(const Request& request) const {
  std::string rel = request.path;
  if (rel.empty() || rel.back() == '/') rel += "index.html";
  const fs::path relative = fs::path(rel).relative_path();
  for (const auto& part : relative) {
    if (part == ".." || part == ".") return Response::error(404, "no such file: " + request.path);
  }
  std::error_code ec;
  // Symlinks are resolved first: a link out of the folder is outside it.
  const fs::path target = fs::weakly_canonical(*static_dir / relative, ec);
  const std::string root = static_dir->string() + "/";
  if (ec || target.string().rfind(root, 0) != 0 || !fs::is_regular_file(target, ec)) {
    return Response::error(404, "no such file: " + request.path);
  }
  Response r;
  r.content_type = content_type_for(target);
  r.file = target;
  r.headers.emplace_back("Cache-Control", "no-cache");
  return r;
}

// ---------------------------------------------------------------------------------------------

Server::Server(Limits limits, Access access) : impl_(std::make_unique<Impl>(limits, std::move(access))) {}

Server::~Server() { stop(); }

void Server::route(const std::string& method, const std::string& pattern, Handler handler, bool open) {
  impl_->routes.push_back({method, std::regex(pattern), std::move(handler), open});
}

void Server::set_static_dir(const fs::path& dir) {
  std::error_code ec;
  const fs::path canonical = fs::canonical(dir, ec);
  if (!ec) impl_->static_dir = canonical;
}

int Server::listen(const std::string& address, int port) {
  const tcp::endpoint endpoint(net::ip::make_address(address == "localhost" ? "127.0.0.1" : address),
                               static_cast<unsigned short>(port));
  auto& acceptor = impl_->acceptor;
  acceptor.open(endpoint.protocol());
  acceptor.set_option(net::socket_base::reuse_address(true));
  acceptor.bind(endpoint);
  acceptor.listen(net::socket_base::max_listen_connections);
  const int bound = acceptor.local_endpoint().port();
  impl_->hosts.configure(address, bound, impl_->access.allowed_hosts);
  return bound;
}

void Server::start(int threads) {
  impl_->accept();
  for (int i = 0; i < threads; ++i) {
    impl_->threads.emplace_back([this] {
      for (;;) {
        try {
          impl_->ioc.run();
          return;
        } catch (const std::exception& e) {
          // A handler's bug must not take the server (and the STOP route) down with it.
          std::cerr << "selftune: http: " << e.what() << "\n";
        }
      }
    });
  }
}

void Server::stop() {
  if (impl_->stopping.exchange(true)) return;
  net::post(impl_->ioc, [this] {
    beast::error_code ec;
    impl_->acceptor.close(ec);
    impl_->accept_retry.cancel();
  });
  impl_->ioc.stop();
  for (auto& t : impl_->threads) t.join();
  impl_->threads.clear();
}

Stats Server::stats() const {
  return {impl_->open.load(), impl_->total.load(), impl_->evicted.load()};
}

}  // namespace selftune::http
