#pragma once
// The HTTP API of ARCHITECTURE.md as routes on the HTTP layer: each route parses its input,
// calls the control server and maps errors to a status by their type (core/error.hpp).

#include "server/control_server.hpp"
#include "server/http_server.hpp"

namespace selftune {

/// Registers every route of the API and the dashboard's files.
void install_http_api(http::Server& http, ControlServer& server);

}  // namespace selftune
