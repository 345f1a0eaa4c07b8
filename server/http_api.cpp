#include "server/http_api.hpp"

#include <netinet/tcp.h>

#include <chrono>
#include <fstream>
#include <sstream>

namespace selftune {

using nlohmann::json;

namespace {

void send_json(httplib::Response& res, int status, const json& body) {
  res.status = status;
  // Replace invalid UTF-8 (an error message may quote the client's bytes) instead of throwing.
  res.set_content(body.dump(-1, ' ', false, json::error_handler_t::replace), "application/json");
}

void send_error(httplib::Response& res, int status, const std::string& message, const std::string& field = "") {
  send_json(res, status, {{"error", message}, {"field", field}});
}

/// Parses the request body as JSON; answers 400 and returns false if it is not.
bool parse_body(const httplib::Request& req, httplib::Response& res, json& out) {
  try {
    out = parse_json_text(req.body);
    return true;
  } catch (const InputError& e) {
    send_error(res, 400, e.what(), e.field());
    return false;
  }
}

bool is_write(const std::string& method) { return method == "POST" || method == "PATCH" || method == "PUT" || method == "DELETE"; }

/// Runs `handler`, turning bad input into 400 and other failures into the right status.
template <typename F>
void guarded(httplib::Response& res, F&& handler) {
  try {
    handler();
  } catch (const InputError& e) {
    send_error(res, 400, e.what(), e.field());
  } catch (const std::exception& e) {
    const std::string message = e.what();
    send_error(res, message.rfind("busy", 0) == 0 ? 409 : 503, message);
  }
}

/// 405 with the allowed methods for the API paths, so a wrong method is not a bare 404.
void method_not_allowed(httplib::Server& http, const std::string& pattern, const std::string& allow) {
  auto handler = [allow](const httplib::Request& req, httplib::Response& res) {
    res.set_header("Allow", allow);
    send_error(res, 405, req.method + " is not allowed here; use " + allow);
  };
  for (const char* method : {"GET", "POST", "PATCH", "PUT", "DELETE"}) {
    if (allow.find(method) != std::string::npos) continue;
    const std::string m = method;
    if (m == "GET") http.Get(pattern, handler);
    if (m == "POST") http.Post(pattern, handler);
    if (m == "PATCH") http.Patch(pattern, handler);
    if (m == "PUT") http.Put(pattern, handler);
    if (m == "DELETE") http.Delete(pattern, handler);
  }
}

}  // namespace

void install_http_api(httplib::Server& http, ControlServer& server) {
  const ServeOptions& options = server.options();
  http.set_payload_max_length(kMaxBodyBytes);
  // TCP_NODELAY, inherited by the accepted sockets: without it Nagle's algorithm and delayed
  // ACKs hold each keep-alive response ~40 ms (measured: 150 instead of thousands of req/s).
  http.set_socket_options([](socket_t sock) {
    httplib::default_socket_options(sock);
    int one = 1;
    setsockopt(sock, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
  });
  // A client that stops reading is given up on after this long, freeing its thread.
  http.set_write_timeout(2, 0);
  http.set_read_timeout(5, 0);

  http.set_pre_routing_handler([&options](const httplib::Request& req, httplib::Response& res) {
    // No response compression: on a lab network it costs far more than it saves (cpp-httplib
    // uses brotli at its slowest setting: ~250 ms of CPU per page load, and on every stream
    // batch). httplib decides from this header when it writes the response; the Request it
    // passes here is its own non-const object, so removing the header is well defined.
    const_cast<httplib::Request&>(req).headers.erase("Accept-Encoding");
    if (!options.token.empty() && is_write(req.method)) {
      const std::string expected = "Bearer " + options.token;
      if (req.get_header_value("Authorization") != expected) {
        res.set_header("WWW-Authenticate", "Bearer");
        send_error(res, 401, "this endpoint needs Authorization: Bearer <token>");
        return httplib::Server::HandlerResponse::Handled;
      }
    }
    return httplib::Server::HandlerResponse::Unhandled;
  });

  http.Get("/api/health", [&server](const httplib::Request&, httplib::Response& res) {
    send_json(res, 200, server.health());
  });
  http.Get("/api/state", [&server](const httplib::Request&, httplib::Response& res) {
    guarded(res, [&] { send_json(res, 200, server.state()); });
  });
  http.Get("/api/config", [&server](const httplib::Request&, httplib::Response& res) {
    send_json(res, 200, server.config());
  });
  http.Patch("/api/config", [&server](const httplib::Request& req, httplib::Response& res) {
    json body;
    if (!parse_body(req, res, body)) return;
    guarded(res, [&] {
      if (!body.is_object()) throw InputError("", "the body must be an object of settings");
      const auto result = server.submit(body, false);
      send_json(res, 200, {{"ok", true}, {"seq", result.seq}, {"applied", result.applied}, {"settings", result.settings}});
    });
  });
  http.Post("/api/commands", [&server](const httplib::Request& req, httplib::Response& res) {
    json body;
    if (!parse_body(req, res, body)) return;
    guarded(res, [&] {
      const auto result = server.submit(body, true);
      send_json(res, 200, {{"ok", true}, {"seq", result.seq}, {"applied", result.applied}, {"settings", result.settings}});
    });
  });

  http.Get("/api/stream", [&server](const httplib::Request&, httplib::Response& res) {
    auto client = server.hub().connect();
    if (!client) {
      send_error(res, 503, "too many stream clients (" + std::to_string(server.hub().max_clients()) + ")");
      return;
    }
    {
      std::lock_guard lock(client->mutex);
      client->queue.push_back(server.hello_event());
    }
    res.set_header("Cache-Control", "no-store");
    res.set_header("X-Accel-Buffering", "no");
    res.set_chunked_content_provider(
        "text/event-stream",
        [client, &server](std::size_t, httplib::DataSink& sink) {
          std::shared_ptr<const std::string> event;
          {
            std::unique_lock lock(client->mutex);
            client->ready.wait_for(lock, std::chrono::seconds(1),
                                   [&] { return !client->queue.empty() || client->dropped || client->closed; });
            if (client->dropped || client->closed) return false;
            if (!client->queue.empty()) {
              event = client->queue.front();
              client->queue.pop_front();
            }
          }
          if (!event) {
            static const std::string keepalive = ": keepalive\n\n";
            return sink.write(keepalive.data(), keepalive.size());
          }
          if (sink.write(event->data(), event->size())) return true;
          server.hub().count_failed_write();
          return false;
        },
        [&server, client](bool) { server.hub().disconnect(client); });
  });

  http.Get("/api/runs", [&server](const httplib::Request&, httplib::Response& res) {
    send_json(res, 200, server.list_runs());
  });
  http.Post("/api/runs", [&server](const httplib::Request& req, httplib::Response& res) {
    json body;
    if (!parse_body(req, res, body)) return;
    guarded(res, [&] { send_json(res, 201, server.start_run(body)); });
  });
  http.Get(R"(/api/runs/(\d{1,9}))", [&server](const httplib::Request& req, httplib::Response& res) {
    const auto run = server.run(std::stoi(req.matches[1]));
    if (!run) return send_error(res, 404, "no run " + std::string(req.matches[1]));
    send_json(res, 200, *run);
  });
  http.Get(R"(/api/runs/(\d{1,9})/log\.csv)", [&server](const httplib::Request& req, httplib::Response& res) {
    const int id = std::stoi(req.matches[1]);
    const auto path = server.run_log(id);
    if (!path) return send_error(res, 404, "no log for run " + std::string(req.matches[1]));
    std::ifstream in(*path, std::ios::binary);
    std::ostringstream content;
    content << in.rdbuf();
    res.set_header("Content-Disposition", "attachment; filename=\"" + path->filename().string() + "\"");
    res.set_content(content.str(), "text/csv");
  });
  // Anything else under /api/runs/ (bad ids, traversal attempts) is a clean 404.
  http.Get(R"(/api/runs/(.*))", [](const httplib::Request& req, httplib::Response& res) {
    send_error(res, 404, "no such run resource: " + req.path);
  });

  http.Get("/metrics", [&server](const httplib::Request&, httplib::Response& res) {
    res.set_content(server.metrics(), "text/plain; version=0.0.4");
  });

  method_not_allowed(http, "/api/health", "GET");
  method_not_allowed(http, "/api/state", "GET");
  method_not_allowed(http, "/api/config", "GET, PATCH");
  method_not_allowed(http, "/api/commands", "POST");
  method_not_allowed(http, "/api/stream", "GET");
  method_not_allowed(http, "/api/runs", "GET, POST");
  method_not_allowed(http, "/metrics", "GET");

  // The dashboard. cpp-httplib's mount point refuses paths that climb out of the folder.
  if (!options.web_dir.empty()) http.set_mount_point("/", options.web_dir);
  http.set_error_handler([](const httplib::Request& req, httplib::Response& res) {
    if (res.status == 404 && req.path.rfind("/api/", 0) == 0 && res.body.empty()) {
      send_error(res, 404, "no such endpoint: " + req.method + " " + req.path);
    } else if (res.status == 413) {
      send_error(res, 413, "request body over " + std::to_string(kMaxBodyBytes) + " bytes");
    } else if (res.body.empty()) {
      res.set_content(std::to_string(res.status) + "\n", "text/plain");
    }
  });
}

}  // namespace selftune
