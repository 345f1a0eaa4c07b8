#include "server/http_api.hpp"

#include <algorithm>
#include <cmath>
#include <map>

namespace selftune {

using nlohmann::json;
using http::Request;
using http::Responder;
using http::Response;

namespace {

/// The status of each kind of error: by type, never by message text.
int status_of(Error::Kind kind) {
  switch (kind) {
    case Error::Kind::input: return 400;
    case Error::Kind::busy: return 409;
    case Error::Kind::not_found: return 404;
    case Error::Kind::driver: return 503;
    case Error::Kind::storage: return 507;
    case Error::Kind::unavailable: return 503;
  }
  return 500;
}

/// Runs `handler`, answering its errors.
template <typename F>
void guarded(const Responder& respond, F&& handler) {
  try {
    handler();
  } catch (const InputError& e) {
    respond.send(Response::error(400, e.what(), e.field()));
  } catch (const Error& e) {
    respond.send(Response::error(status_of(e.kind()), e.what()));
  } catch (const std::exception& e) {
    respond.send(Response::error(500, std::string("internal error: ") + e.what()));
  }
}

/// Answers a command once the loop has applied it (or the wait ran out: "applied": false).
void answer_when_applied(ControlServer& server, const SettingsStore::Submitted& submitted, const Responder& respond) {
  json settings = to_json(submitted.settings.settings);
  if (submitted.settings.plant) settings["plant"] = to_json(*submitted.settings.plant);
  const std::uint64_t seq = submitted.seq;
  const json stopped = submitted.settings.stopped
                           ? json{{"by", submitted.settings.stopped->by}, {"at", submitted.settings.stopped->at}}
                           : json(nullptr);
  server.settings().when_applied(seq, server.apply_timeout(), [respond, seq, settings, stopped](bool applied) {
    respond.send(Response::json(
        200, {{"ok", true}, {"seq", seq}, {"applied", applied}, {"settings", settings}, {"stopped", stopped}}));
  });
}

int run_id(const Request& req) { return std::stoi(req.params.at(0)); }

/// The query's parameters, read strictly from the raw text: only `allowed` names, each once,
/// each with a plain decimal value (digits, at most one '.'). Throws InputError naming it.
std::map<std::string, double> numeric_query(const Request& req, std::initializer_list<std::string_view> allowed) {
  std::map<std::string, double> out;
  for (std::string_view rest = req.query; !rest.empty();) {
    const auto amp = rest.find('&');
    const std::string_view part = rest.substr(0, amp);
    rest = amp == std::string_view::npos ? std::string_view() : rest.substr(amp + 1);
    const auto eq = part.find('=');
    const std::string name(part.substr(0, eq));
    const std::string value(eq == std::string_view::npos ? std::string_view() : part.substr(eq + 1));
    if (std::find(allowed.begin(), allowed.end(), name) == allowed.end()) {
      std::string names;
      for (const auto& a : allowed) names += (names.empty() ? "" : ", ") + std::string(a);
      throw InputError(name, "unknown query parameter \"" + name.substr(0, 40) + "\" (this path takes " + names + ")");
    }
    if (out.count(name) != 0) throw InputError(name, name + " is given twice");
    const bool plain = !value.empty() && value.size() <= 12 && value.front() != '.' && value.back() != '.' &&
                       std::count(value.begin(), value.end(), '.') <= 1 &&
                       std::all_of(value.begin(), value.end(), [](char c) { return (c >= '0' && c <= '9') || c == '.'; });
    if (!plain) throw InputError(name, name + " must be a plain number, not \"" + value.substr(0, 40) + "\"");
    out[name] = std::stod(value);
  }
  return out;
}

/// `value` as an integer within [lo, hi]. Throws InputError naming `name`.
int integer_in(double value, const std::string& name, int lo, int hi) {
  if (value != std::floor(value) || value < lo || value > hi) {
    throw InputError(name, name + " must be a whole number in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]");
  }
  return static_cast<int>(value);
}

}  // namespace

void install_http_api(http::Server& http, ControlServer& server) {
  http.route("GET", "/api/health", [&server](const Request&, Responder respond) {
    guarded(respond, [&] { respond.send(Response::json(200, server.health())); });
  });
  http.route("GET", "/api/state", [&server](const Request&, Responder respond) {
    guarded(respond, [&] { respond.send(Response::json(200, server.state())); });
  });
  http.route("GET", "/api/config", [&server](const Request&, Responder respond) {
    guarded(respond, [&] { respond.send(Response::json(200, server.config())); });
  });
  http.route("PATCH", "/api/config", [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      const json body = parse_json_text(req.body);
      if (!body.is_object()) throw InputError("", "the body must be an object of settings");
      answer_when_applied(server, server.submit(body, SettingsStore::Scope::config), respond);
    });
  });
  http.route("POST", "/api/commands", [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      answer_when_applied(server, server.submit(parse_json_text(req.body), SettingsStore::Scope::command), respond);
    });
  });

  // The emergency stop: no token, no body. Latched until {"resume": true}.
  http.route(
      "POST", "/api/stop",
      [&server](const Request& req, Responder respond) {
        guarded(respond, [&] {
          const std::string agent = req.header("User-Agent");
          answer_when_applied(server, server.stop(agent.find("Mozilla") != std::string::npos ? "dashboard" : "api"),
                              respond);
        });
      },
      true);

  http.route("GET", "/api/stream", [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      // Read strictly from the raw query: once, exactly 0 or 1 (a %00 that does not decode is
      // not "no parameter").
      int history = -1;
      for (std::string_view rest = req.query; !rest.empty();) {
        const auto amp = rest.find('&');
        const std::string_view part = rest.substr(0, amp);
        rest = amp == std::string_view::npos ? std::string_view() : rest.substr(amp + 1);
        if (part.substr(0, part.find('=')) != "history") continue;
        if (history != -1) return respond.send(Response::error(400, "history is given twice", "history"));
        if (part != "history=0" && part != "history=1") {
          return respond.send(Response::error(400, "history must be 0 or 1, not \"" + std::string(part.substr(std::min(part.size(), std::size_t{8}))) + "\"", "history"));
        }
        history = part.back() - '0';
      }
      auto source = server.connect_stream(history == 1);
      if (!source) {
        return respond.send(Response::error(
            503, "too many stream clients (" + std::to_string(server.options().max_stream_clients) + ")"));
      }
      respond.stream(std::move(source));
    });
  });

  http.route("GET", "/api/runs", [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      // Without a query: every run, oldest first, as before paging (kept for one release).
      if (req.query.empty()) return respond.send(Response::json(200, server.runs().list()));
      const auto q = numeric_query(req, {"limit", "before", "summary"});
      const int limit = q.count("limit") ? integer_in(q.at("limit"), "limit", 1, 1000) : 50;
      const int before = q.count("before") ? integer_in(q.at("before"), "before", 1, 999999999) : 0;
      const int summary = q.count("summary") ? integer_in(q.at("summary"), "summary", 0, 1) : 1;
      respond.send(Response::json(200, server.runs().page(limit, before, summary == 1)));
    });
  });
  http.route("POST", "/api/runs", [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      const json run = server.runs().start(parse_json_text(req.body));
      Response r = Response::json(201, run);
      r.headers.emplace_back("Location", "/api/runs/" + std::to_string(run["id"].get<int>()));
      respond.send(std::move(r));
    });
  });
  // Ids as the server writes them: no sign, no leading zero, so each run has one address.
  const std::string id = "([1-9][0-9]{0,8})";
  http.route("GET", "/api/runs/" + id, [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      const auto q = numeric_query(req, {"wait"});
      if (q.count("wait")) {
        // A long poll: the answer comes when the run ends, or after `wait` seconds as it stands.
        const double wait = q.at("wait");
        if (!(wait <= 60)) throw InputError("wait", "wait must be in [0, 60] s: ask again for longer");
        server.runs().when_ended(run_id(req), std::chrono::duration_cast<RunRecorder::Clock::duration>(
                                                   std::chrono::duration<double>(wait)),
                                 [respond](json run) {
                                   if (run.is_null()) return respond.send(Response::error(404, "the run is gone"));
                                   respond.send(Response::json(200, run));
                                 });
        return;
      }
      const auto run = server.runs().get(run_id(req));
      if (!run) throw NotFoundError("no run " + req.params[0]);
      respond.send(Response::json(200, *run));
    });
  });
  http.route("POST", "/api/runs/" + id + "/cancel", [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      const json body = req.body.empty() ? json::object() : parse_json_text(req.body);
      json_detail::require_object(body, "");
      if (!body.empty()) json_detail::unknown_key(body.begin().key());
      respond.send(Response::json(200, server.runs().cancel(run_id(req))));
    });
  });
  http.route("GET", "/api/runs/" + id + "/log\\.csv", [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      const auto path = server.runs().log_path(run_id(req));
      if (!path) throw NotFoundError("no log for run " + req.params[0]);
      Response r;
      r.content_type = "text/csv";
      r.file = *path;
      r.headers.emplace_back("Content-Disposition", "attachment; filename=\"" + path->filename().string() + "\"");
      respond.send(std::move(r));
    });
  });

  // An experiment file, run in virtual time on the simulator beside the live loop; the answer
  // (summary and CSV log) comes when it has run.
  http.route("POST", "/api/experiments", [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      server.experiments().start(parse_json_text(req.body), [respond](json result) {
        if (result.contains("error")) {
          respond.send(Response::error(500, "the experiment failed: " + result["error"].get<std::string>()));
        } else {
          respond.send(Response::json(200, result));
        }
      });
    });
  });
  http.route("GET", "/api/presets", [&server](const Request&, Responder respond) {
    guarded(respond, [&] { respond.send(Response::json(200, server.presets().list())); });
  });
  // The name as the path gives it, percent-decoded ("Slow%20and%20safe").
  const std::string preset = "([^/]{1,200})";
  http.route("PUT", "/api/presets/" + preset, [&server](const Request& req, Responder respond) {
    guarded(respond, [&] { respond.send(Response::json(200, server.presets().put(req.params[0], parse_json_text(req.body)))); });
  });
  http.route("DELETE", "/api/presets/" + preset, [&server](const Request& req, Responder respond) {
    guarded(respond, [&] {
      server.presets().remove(req.params[0]);
      respond.send(Response::json(200, {{"deleted", req.params[0]}}));
    });
  });
  http.route("GET", "/metrics", [&server, &http](const Request&, Responder respond) {
    guarded(respond, [&] {
      MetricsInputs in = server.metrics_inputs();
      const http::Stats stats = http.stats();
      in.http_connections = stats.connections;
      in.http_connections_evicted = stats.connections_evicted;
      Response r;
      r.content_type = "text/plain; version=0.0.4";
      r.body = metrics_text(in);
      respond.send(std::move(r));
    });
  });

  if (!server.options().web_dir.empty()) http.set_static_dir(server.options().web_dir);
}

}  // namespace selftune
