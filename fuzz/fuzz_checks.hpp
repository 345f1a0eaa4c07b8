#pragma once
// What the fuzz targets check beyond "no crash": invariants of an accepted input, and an
// independent model of what the parser should have produced (the input as a JSON merge patch
// on the current settings). Shared by fuzz_command.cpp and fuzz_experiment.cpp.
//
// A failed check prints its name and aborts, which libFuzzer reports as a crash and saves the
// input. SELFTUNE_FUZZ_SKIP=name,name... turns named checks off, for triage only: it lets a
// long run look past a known finding until it is fixed.

#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <string>

#include "core/sample.hpp"
#include "core/settings.hpp"
#include "drivers/sim/sim_motor.hpp"
#include "server/json_settings.hpp"

namespace selftune::fuzz {

using nlohmann::json;

/// Check names that SELFTUNE_FUZZ_SKIP turns off.
inline bool skipped(const char* name) {
  static const std::string list = [] {
    const char* env = std::getenv("SELFTUNE_FUZZ_SKIP");
    return env == nullptr ? std::string() : "," + std::string(env) + ",";
  }();
  return !list.empty() && list.find("," + std::string(name) + ",") != std::string::npos;
}

[[noreturn]] inline void fail(const char* name, const char* condition, const std::string& detail, const char* file,
                              int line) {
  std::fprintf(stderr, "\n==== selftune fuzz check \"%s\" failed at %s:%d\n     %s\n     %s\n", name, file, line,
               condition, detail.c_str());
  std::fflush(stderr);
  std::abort();
}

}  // namespace selftune::fuzz

/// CHECK(name, condition, detail): `detail` (a std::string expression) is built only on failure.
#define SELFTUNE_FUZZ_CHECK(name, condition, detail)                                     \
  do {                                                                                   \
    if (!(condition) && !::selftune::fuzz::skipped(name)) {                              \
      ::selftune::fuzz::fail(name, #condition, (detail), __FILE__, __LINE__);            \
    }                                                                                    \
  } while (false)

namespace selftune::fuzz {

/// Parses bytes as JSON the way the HTTP API, --config and experiment files do
/// (parse_json_text: malformed JSON, numbers out of range and deep nesting are an InputError).
/// What it refuses only for its depth is parsed without the limit all the same, so the
/// parsers' own guard (check_depth, for callers that build JSON themselves) is fuzzed too.
/// False for input that is not JSON at all. Any other exception escapes: a bug.
inline bool parse_bytes(const std::uint8_t* data, std::size_t size, json& out) {
  const std::string text(reinterpret_cast<const char*>(data), size);
  try {
    out = parse_json_text(text);
    return true;
  } catch (const InputError&) {
  }
  try {
    out = json::parse(text);
    return true;
  } catch (const json::exception&) {
    return false;
  }
}

/// Exact equality with numbers compared by value: nlohmann's operator== casts an unsigned
/// to int64 before comparing it with a signed integer (2^64 - 1 == -1), which would hide
/// exactly the wrap-arounds this is looking for.
inline bool same(const json& a, const json& b) {
  if (a.is_number() && b.is_number()) {
    if (a.is_number_float() || b.is_number_float()) return a.get<double>() == b.get<double>();
    if (a.is_number_unsigned() && b.is_number_unsigned()) return a.get<std::uint64_t>() == b.get<std::uint64_t>();
    if (!a.is_number_unsigned() && !b.is_number_unsigned()) return a.get<std::int64_t>() == b.get<std::int64_t>();
    const json& u = a.is_number_unsigned() ? a : b;
    const json& s = a.is_number_unsigned() ? b : a;
    return s.get<std::int64_t>() >= 0 && static_cast<std::uint64_t>(s.get<std::int64_t>()) == u.get<std::uint64_t>();
  }
  if (a.type() != b.type()) return false;
  if (a.is_object()) {
    if (a.size() != b.size()) return false;
    for (const auto& [key, value] : a.items()) {
      const auto it = b.find(key);
      if (it == b.end() || !same(value, *it)) return false;
    }
    return true;
  }
  if (a.is_array()) {
    if (a.size() != b.size()) return false;
    for (std::size_t i = 0; i < a.size(); ++i) {
      if (!same(a[i], b[i])) return false;
    }
    return true;
  }
  return a == b;
}

/// A copy with every unsigned integer that fits stored as a signed one. nlohmann's parser makes
/// every non-negative integer unsigned, but C++ that builds JSON (json{{"seed", 7}}) makes it
/// signed: the parser must read both the same (check "int_repr").
inline json as_signed(const json& j) {
  if (j.is_number_unsigned() && j.get<std::uint64_t>() <= static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max())) {
    return json(static_cast<std::int64_t>(j.get<std::uint64_t>()));
  }
  if (j.is_object()) {
    json out = json::object();
    for (const auto& [key, value] : j.items()) out[key] = as_signed(value);
    return out;
  }
  if (j.is_array()) {
    json out = json::array();
    for (const auto& value : j) out.push_back(as_signed(value));
    return out;
  }
  return j;
}

/// Every number in `j` is finite (nlohmann stores NaN and inf but dumps them as null).
inline bool all_finite(const json& j) {
  if (j.is_number_float()) return std::isfinite(j.get<double>());
  if (j.is_structured()) {
    for (const auto& item : j) {
      if (!all_finite(item)) return false;
    }
  }
  return true;
}

inline std::string show(const json& j) { return j.dump(-1, ' ', false, json::error_handler_t::replace); }

/// The model of parse_settings_patch: `patch` merged (RFC 7386) onto `current`, which is the
/// to_json of the settings before. theta0 is stored in a fixed array of 2 kMaxOrder entries,
/// so an order change without a new theta0 reads the same storage at the new length.
inline json expected_settings(const json& patch, json current) {
  const int order_before = current["estimator"]["order"].get<int>();
  json theta_storage = current["estimator"]["theta0"];
  current.merge_patch(patch);
  const int order_after = current["estimator"]["order"].get<int>();
  const bool theta_given = patch.contains("estimator") && patch["estimator"].contains("theta0");
  if (order_after != order_before && !theta_given) {
    while (theta_storage.size() < static_cast<std::size_t>(2 * kMaxOrder)) theta_storage.push_back(0.0);
    json theta = json::array();
    for (int i = 0; i < 2 * order_after; ++i) theta.push_back(theta_storage[static_cast<std::size_t>(i)]);
    current["estimator"]["theta0"] = theta;
  }
  return current;
}

/// The model of parse_plant_patch: a "preset" replaces the whole plant before any other key;
/// flat motor keys go under "motor"; keys are visited in the parser's order (sorted), so a
/// nested "motor" wins over flat keys; "motor" and "friction" objects merge.
inline json expected_plant(const json& patch, json current) {
  if (patch.contains("preset") && patch["preset"].is_string()) {
    if (const auto preset = selftune::sim_plant_preset(patch["preset"].get<std::string>())) current = to_json(*preset);
  }
  for (const auto& [key, value] : patch.items()) {
    if (key == "preset") continue;
    if (key == "La" || key == "Ra" || key == "Jm" || key == "Bm" || key == "Kb" || key == "Km") {
      current["motor"][key] = value;
    } else if (key == "motor" || key == "friction") {
      current[key].merge_patch(value);
      // A coulomb without a static raises static to it (break-away >= sliding friction).
      if (key == "friction" && value.is_object() && value.contains("coulomb") && !value.contains("static") &&
          value["coulomb"].is_number() && current[key]["static"].is_number()) {
        current[key]["static"] = std::max(current[key]["static"].get<double>(), value["coulomb"].get<double>());
      }
    } else {
      current[key] = value;
    }
  }
  return current;
}

struct ExpectedCommand {
  json settings;
  json plant;  ///< null when no element had a "plant" key
  bool reset_estimator = false;
};

/// The model of parse_command: each element in order, "plant" and "reset_estimator" taken out.
inline ExpectedCommand expected_command(const json& command, const json& settings, const json& plant) {
  ExpectedCommand out{settings, nullptr, false};
  json elements = command.is_array() ? command : json::array({command});
  for (const auto& element : elements) {
    json loop_part = json::object();
    for (const auto& [key, value] : element.items()) {
      if (key == "reset_estimator") {
        out.reset_estimator = out.reset_estimator || value.get<bool>();
      } else if (key == "plant") {
        out.plant = expected_plant(value, out.plant.is_null() ? plant : out.plant);
      } else {
        loop_part[key] = value;
      }
    }
    out.settings = expected_settings(loop_part, out.settings);
  }
  return out;
}

/// Invariants of settings any parser accepted: they validate, every number is finite, and
/// they survive GET /api/config -> PATCH (to_json, dump, parse, parse_settings_patch in
/// experiment scope from the defaults) unchanged.
inline void check_accepted_settings(const LoopSettings& s, const char* where) {
  const auto error = s.validate();
  SELFTUNE_FUZZ_CHECK("validate", !error, std::string(where) + ": accepted settings fail validate(): " +
                                              (error ? error->message : ""));
  const json j = to_json(s);
  SELFTUNE_FUZZ_CHECK("finite", all_finite(j), std::string(where) + ": to_json has a non-finite number: " + show(j));
  try {
    const LoopSettings again = parse_settings_patch(json::parse(j.dump()), LoopSettings{}, SettingsScope::experiment);
    const json j2 = to_json(again);
    SELFTUNE_FUZZ_CHECK("round_trip", same(j, j2),
                        std::string(where) + ": round trip changed the settings:\n     " + show(j) + "\n  -> " + show(j2));
  } catch (const InputError& e) {
    SELFTUNE_FUZZ_CHECK("round_trip", false,
                        std::string(where) + ": to_json of accepted settings is refused: " + e.what() + "\n     " + show(j));
  }
}

inline void check_accepted_plant(const SimPlantSettings& p, const char* where) {
  const auto error = p.validate();
  SELFTUNE_FUZZ_CHECK("validate", !error, std::string(where) + ": accepted plant fails validate(): " +
                                              (error ? error->message : ""));
  const json j = to_json(p);
  SELFTUNE_FUZZ_CHECK("finite", all_finite(j), std::string(where) + ": plant to_json has a non-finite number: " + show(j));
  try {
    const json j2 = to_json(parse_plant_patch(json::parse(j.dump()), SimPlantSettings{}));
    SELFTUNE_FUZZ_CHECK("round_trip", same(j, j2),
                        std::string(where) + ": plant round trip changed it:\n     " + show(j) + "\n  -> " + show(j2));
  } catch (const InputError& e) {
    SELFTUNE_FUZZ_CHECK("round_trip", false,
                        std::string(where) + ": to_json of an accepted plant is refused: " + e.what() + "\n     " + show(j));
  }
}

/// One sample's record is sane: the voltage is finite and within the limit, the estimate and
/// P finite (ERLS commits only finite updates).
inline void check_sample(const Sample& s, double voltage_limit, const char* where) {
  SELFTUNE_FUZZ_CHECK("loop_output", std::isfinite(s.u) && std::abs(s.u) <= voltage_limit,
                      std::string(where) + ": n " + std::to_string(s.n) + " u " + std::to_string(s.u) +
                          " with voltage_limit " + std::to_string(voltage_limit));
  bool theta_finite = true;
  for (double v : s.theta) theta_finite = theta_finite && std::isfinite(v);
  SELFTUNE_FUZZ_CHECK("loop_estimate", theta_finite && std::isfinite(s.p_trace),
                      std::string(where) + ": n " + std::to_string(s.n) + " estimate or P trace not finite");
  // A deviation is NaN before the first update, never negative (sqrt of the diagonal of P M P').
  bool std_sane = true;
  for (double v : s.theta_std) std_sane = std_sane && !(v < 0.0);
  SELFTUNE_FUZZ_CHECK("loop_deviation", std_sane,
                      std::string(where) + ": n " + std::to_string(s.n) + " a negative estimate deviation");
}

}  // namespace selftune::fuzz
