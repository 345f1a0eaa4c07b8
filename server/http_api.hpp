#pragma once
// The HTTP API of ARCHITECTURE.md on cpp-httplib: routes, auth, limits, static dashboard.

#include "server/control_server.hpp"

#include <httplib.h>
// <resolv.h>, which httplib includes, defines _res as a macro; Eigen uses _res as a name.
#undef _res

namespace selftune {

inline constexpr std::size_t kMaxBodyBytes = 64 * 1024;

/// Registers every route of the API and the static files on `http`.
void install_http_api(httplib::Server& http, ControlServer& server);

}  // namespace selftune
