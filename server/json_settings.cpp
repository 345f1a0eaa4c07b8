#include "server/json_settings.hpp"

#include <algorithm>
#include <array>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <sstream>
#include <limits>
#include <map>
#include <numbers>
#include <optional>
#include <set>

namespace selftune {

using nlohmann::json;

namespace json_detail {

namespace {
std::string type_name(const json& value) {
  return value.is_null() ? "null" : value.type_name();
}
}  // namespace

double get_number(const json& value, const std::string& field) {
  if (!value.is_number()) throw InputError(field, field + " must be a number, not " + type_name(value));
  const double v = value.get<double>();
  if (!std::isfinite(v)) throw InputError(field, field + " must be finite");
  return v;
}

int get_int(const json& value, const std::string& field) {
  // is_number_integer() is true for unsigned values too, and get<int64_t>() would wrap
  // 18446744073709551615 to -1: unsigned ones are checked on their own (found by fuzzing).
  if (value.is_number_unsigned()) {
    const auto v = value.get<std::uint64_t>();
    if (v > static_cast<std::uint64_t>(std::numeric_limits<int>::max())) {
      throw InputError(field, field + " " + value.dump() + " is out of range");
    }
    return static_cast<int>(v);
  }
  if (value.is_number_integer()) {
    const auto v = value.get<std::int64_t>();
    if (v < std::numeric_limits<int>::min() || v > std::numeric_limits<int>::max()) {
      throw InputError(field, field + " " + value.dump() + " is out of range");
    }
    return static_cast<int>(v);
  }
  if (value.is_number_float()) {
    const double v = value.get<double>();
    if (std::isfinite(v) && v == std::floor(v) && std::abs(v) < 2e9) return static_cast<int>(v);
  }
  throw InputError(field, field + " must be an integer, not " + (value.is_number() ? value.dump() : type_name(value)));
}

bool get_bool(const json& value, const std::string& field) {
  if (!value.is_boolean()) throw InputError(field, field + " must be true or false, not " + type_name(value));
  return value.get<bool>();
}

std::string get_string(const json& value, const std::string& field) {
  if (!value.is_string()) throw InputError(field, field + " must be a string, not " + type_name(value));
  return value.get<std::string>();
}

void require_object(const json& value, const std::string& field) {
  if (!value.is_object()) {
    const std::string name = field.empty() ? "the body" : field;
    throw InputError(field, name + " must be an object, not " + type_name(value));
  }
}

void unknown_key(const std::string& field) { throw InputError(field, "unknown field " + field); }

void check_depth(const json& value, std::size_t max_depth) {
  std::vector<std::pair<const json*, std::size_t>> pending = {{&value, 1}};
  while (!pending.empty()) {
    const auto [node, depth] = pending.back();
    pending.pop_back();
    if (!node->is_structured()) continue;
    if (depth > max_depth) {
      throw InputError("", "input nested deeper than " + std::to_string(max_depth) + " levels");
    }
    for (const auto& child : *node) pending.emplace_back(&child, depth + 1);
  }
}

void check_plant_at(const SimPlantSettings& plant, double Ts, const std::string& prefix) {
  if (auto error = validate_discretization(plant.motor, Ts, prefix + "motor.")) {
    throw InputError(error->field, error->message);
  }
  if (!plant.substepped()) return;
  constexpr int kMaxSubsteps = 100000;  // beyond this a sample costs milliseconds
  const int substeps = SimMotor::substeps_for(plant, Ts);
  if (Ts / plant.substep > kMaxSubsteps) {
    throw InputError(prefix + "substep", prefix + "substep " + detail::format_value(plant.substep) + " s gives more than " +
                                             std::to_string(kMaxSubsteps) + " substeps in a " +
                                             detail::format_value(Ts) + " s sample");
  }
  if (auto error = validate_discretization(plant.motor, Ts / substeps, prefix + "motor.")) {
    throw InputError(error->field, error->message);
  }
}

void check_setpoint_readable(double setpoint, const SimPlantSettings& plant, const std::string& field) {
  if (plant.sensor_dead_band <= 0.0) return;
  const double end = std::numbers::pi - 0.5 * plant.sensor_dead_band;
  const double low = plant.sensor_bias - end, high = plant.sensor_bias + end;
  if (setpoint >= low && setpoint <= high) return;
  throw InputError(field, field + ": setpoint " + detail::format_value(setpoint) +
                              " rad is outside what the sensor reads: with plant.sensor_dead_band " +
                              detail::format_value(plant.sensor_dead_band) + " it is a one-turn potentiometer reading [" +
                              detail::format_value(low) + ", " + detail::format_value(high) +
                              "] rad (sensor_bias included), so the loop could never reach it");
}

}  // namespace json_detail

namespace {

using namespace json_detail;
using Setter = std::function<void(const json&, const std::string&)>;

/// Visits every key of `object` with the setter of that name; any other key is an error.
void read_object(const json& object, const std::string& prefix, const std::map<std::string, Setter>& setters) {
  require_object(object, prefix.empty() ? "" : prefix.substr(0, prefix.size() - 1));
  for (const auto& [key, value] : object.items()) {
    const std::string field = prefix + key;
    const auto it = setters.find(key);
    if (it == setters.end()) unknown_key(field);
    it->second(value, field);
  }
}

Setter number_into(double& target) {
  return [&target](const json& v, const std::string& f) { target = get_number(v, f); };
}
Setter int_into(int& target) {
  return [&target](const json& v, const std::string& f) { target = get_int(v, f); };
}
Setter bool_into(bool& target) {
  return [&target](const json& v, const std::string& f) { target = get_bool(v, f); };
}

void read_estimator(const json& j, EstimatorSettings& s, SettingsScope scope, const std::string& prefix) {
  read_object(j, prefix,
              {{"order",
                [&](const json& v, const std::string& f) {
                  const int order = get_int(v, f);
                  if (scope == SettingsScope::live && order != s.order) {
                    throw InputError(f, f + " cannot change while the loop runs (restart with the new order)");
                  }
                  s.order = order;
                }},
               {"method",
                [&](const json& v, const std::string& f) {
                  const auto text = get_string(v, f);
                  const auto parsed = method_from_string(text);
                  if (!parsed) throw InputError(f, f + " \"" + text + "\" must be \"erls\" or \"iv\"");
                  s.method = *parsed;
                }},
               {"lambda", number_into(s.erls.lambda)},
               {"delta", number_into(s.erls.delta)},
               {"forgetting",
                [&](const json& v, const std::string& f) {
                  const auto text = get_string(v, f);
                  const auto parsed = forgetting_from_string(text);
                  if (!parsed) throw InputError(f, f + " \"" + text + "\" must be \"exponential\" or \"directional\"");
                  s.erls.forgetting = *parsed;
                }},
               {"trace_bound_factor", number_into(s.erls.trace_bound_factor)},
               {"iv_prefilter", number_into(s.iv_prefilter)},
               {"theta0",
                [&](const json& v, const std::string& f) {
                  if (!v.is_array()) throw InputError(f, f + " must be an array of numbers");
                  // "order" sorts first and is not validated yet: an order of 4 must not size
                  // the copy into the 6-entry array (found by fuzzing).
                  if (s.order != 2 && s.order != 3) {
                    throw InputError(prefix + "order", prefix + "order " + std::to_string(s.order) + " must be 2 or 3");
                  }
                  const std::size_t expected = 2 * static_cast<std::size_t>(s.order);
                  if (v.size() != expected) {
                    throw InputError(f, f + " must have " + std::to_string(expected) + " entries [a1..aN, b1..bN] for order " +
                                            std::to_string(s.order) + ", not " + std::to_string(v.size()));
                  }
                  s.theta0.fill(0.0);
                  for (std::size_t i = 0; i < v.size(); ++i) {
                    s.theta0[i] = get_number(v[i], f + "[" + std::to_string(i) + "]");
                  }
                }},
               {"freeze_on_low_excitation", bool_into(s.freeze_on_low_excitation)},
               {"excitation_threshold", number_into(s.excitation_threshold)},
               {"excitation_over_noise", number_into(s.excitation_over_noise)},
               {"excitation_window", int_into(s.excitation_window)},
               {"freeze_after", int_into(s.freeze_after)},
               {"resume_factor", number_into(s.resume_factor)},
               {"freeze_on_no_response", bool_into(s.freeze_on_no_response)},
               {"response_window", int_into(s.response_window)},
               {"friction_model", bool_into(s.friction_model)},
               {"offset_model", bool_into(s.offset_model)},
               {"motion_speed", number_into(s.motion_speed)}});
}

void read_prbs(const json& j, PrbsSettings& s, const std::string& prefix) {
  read_object(j, prefix,
              {{"enabled", bool_into(s.enabled)},
               {"bits", int_into(s.config.bits)},
               {"amplitude",
                [&](const json& v, const std::string& f) {
                  if (v.is_string()) {
                    if (v.get<std::string>() != "auto") {
                      throw InputError(f, f + " \"" + v.get<std::string>() + "\" must be a number of volts or \"auto\"");
                    }
                    s.auto_amplitude = true;  // starts from the amplitude set before
                  } else {
                    s.config.amplitude = get_number(v, f);
                    s.auto_amplitude = false;
                  }
                }},
               {"max_amplitude", number_into(s.max_amplitude)},
               {"seed",
                [&](const json& v, const std::string& f) {
                  const int seed = get_int(v, f);
                  if (seed < 0) throw InputError(f, f + " " + std::to_string(seed) + " must be >= 0");
                  s.config.seed = static_cast<std::uint32_t>(seed);
                }},
               {"divider", int_into(s.config.divider)}});
}

void read_pd(const json& j, PdConfig& s, const std::string& prefix) {
  read_object(j, prefix, {{"kp", number_into(s.kp)}, {"kd", number_into(s.kd)}, {"alpha", number_into(s.alpha)}});
}

void read_pole_placement(const json& j, PolePlacementConfig& s, const std::string& prefix) {
  read_object(j, prefix,
              {{"zeta", number_into(s.zeta)},
               {"wn", number_into(s.wn)},
               {"form",
                [&](const json& v, const std::string& f) {
                  const auto text = get_string(v, f);
                  const auto parsed = form_from_string(text);
                  if (!parsed) throw InputError(f, f + " \"" + text + "\" must be \"paper\" or \"2dof\"");
                  s.form = *parsed;
                }},
               {"min_rcond", number_into(s.min_rcond)},
               {"observer_pole", number_into(s.observer_pole)},
               {"friction_compensation", bool_into(s.friction_compensation)},
               {"hold_band", number_into(s.hold_band)}});
}

void read_safety(const json& j, SafetyConfig& s, const std::string& prefix) {
  read_object(j, prefix,
              {{"position_min", number_into(s.position_min)},
               {"position_max", number_into(s.position_max)},
               {"max_rate", number_into(s.max_rate)},
               {"stuck_after", number_into(s.stuck_after)},
               {"runaway_after", number_into(s.runaway_after)}});
}

void read_supervisor(const json& j, SupervisorConfig& s, const std::string& prefix) {
  read_object(j, prefix,
              {{"gain_sign", int_into(s.gain_sign)},
               {"converge_window", int_into(s.converge_window)},
               {"converge_tolerance", number_into(s.converge_tolerance)},
               {"converge_max_std", number_into(s.converge_max_std)},
               {"robust_sigmas", number_into(s.robust_sigmas)},
               {"oscillation_band", number_into(s.oscillation_band)},
               {"reidentify", bool_into(s.reidentify)},
               {"reidentify_timeout", number_into(s.reidentify_timeout)}});
}

Setter mode_into(Mode& target) {
  return [&target](const json& v, const std::string& f) {
    const auto text = get_string(v, f);
    const auto parsed = mode_from_string(text);
    if (!parsed) throw InputError(f, f + " \"" + text + "\" must be one of \"off\", \"pd\", \"adaptive\", \"auto\"");
    target = *parsed;
  };
}

/// The setters of the loop-settings keys, shared by config patches and commands.
std::map<std::string, Setter> settings_setters(LoopSettings& s, SettingsScope scope) {
  return {
      {"sample_time",
       [&s, scope](const json& v, const std::string& f) {
         const double ts = get_number(v, f);
         if (scope == SettingsScope::live && ts != s.sample_time) {
           throw InputError(f, f + " cannot change while the loop runs (restart with --period)");
         }
         s.sample_time = ts;
       }},
      {"setpoint", number_into(s.setpoint)},
      {"mode", mode_into(s.mode)},
      {"identification", bool_into(s.identification)},
      {"voltage_limit", number_into(s.voltage_limit)},
      {"estimator", [&s, scope](const json& v, const std::string& f) { read_estimator(v, s.estimator, scope, f + "."); }},
      {"prbs", [&s](const json& v, const std::string& f) { read_prbs(v, s.prbs, f + "."); }},
      {"pd", [&s](const json& v, const std::string& f) { read_pd(v, s.pd, f + "."); }},
      {"pole_placement", [&s](const json& v, const std::string& f) { read_pole_placement(v, s.pole_placement, f + "."); }},
      {"supervisor", [&s](const json& v, const std::string& f) { read_supervisor(v, s.supervisor, f + "."); }},
      {"safety", [&s](const json& v, const std::string& f) { read_safety(v, s.safety, f + "."); }},
  };
}

void validate_or_throw(const LoopSettings& s, const std::string& prefix) {
  if (auto error = s.validate()) throw InputError(prefix + error->field, prefix + error->message);
}

void apply_one_command(const json& j, ParsedCommand& out, const SimPlantSettings* plant_current, SettingsScope scope,
                       const std::string& prefix) {
  auto setters = settings_setters(out.loop.settings, scope);
  setters["reset_estimator"] = [&out](const json& v, const std::string& f) {
    if (get_bool(v, f)) out.loop.reset_estimator = true;
  };
  setters["plant"] = [&out, plant_current](const json& v, const std::string& f) {
    if (plant_current == nullptr) throw InputError(f, f + " commands are available only with the simulator driver");
    out.plant = parse_plant_patch(v, out.plant ? *out.plant : *plant_current, f + ".");
  };
  if (j.is_object() && j.empty()) throw InputError(prefix.empty() ? "" : prefix.substr(0, prefix.size() - 1), "empty command");
  read_object(j, prefix, setters);
}

}  // namespace

ParsedCommand parse_command(const json& command, const LoopSettings& current, const SimPlantSettings* plant,
                            SettingsScope scope, const std::string& prefix) {
  check_depth(command);
  ParsedCommand out;
  out.loop.settings = current;
  if (command.is_array()) {
    if (command.empty()) throw InputError(prefix, "empty command list");
    for (std::size_t i = 0; i < command.size(); ++i) {
      const std::string element = prefix + "[" + std::to_string(i) + "].";
      apply_one_command(command[i], out, plant, scope, element);
      validate_or_throw(out.loop.settings, element);  // so the error names the element
    }
  } else {
    apply_one_command(command, out, plant, scope, prefix);
  }
  validate_or_throw(out.loop.settings, prefix);
  if (out.plant) check_plant_at(*out.plant, out.loop.settings.sample_time, prefix + "plant.");
  if (plant != nullptr) {
    // A new setpoint against the plant; or a new plant (its sensor's range) against the setpoint.
    const bool setpoint_changed = out.loop.settings.setpoint != current.setpoint;
    check_setpoint_readable(out.loop.settings.setpoint, out.plant ? *out.plant : *plant,
                            prefix + (setpoint_changed || !out.plant ? "setpoint" : "plant.sensor_dead_band"));
  }
  return out;
}

LoopSettings parse_settings_patch(const json& patch, const LoopSettings& current, SettingsScope scope,
                                  const std::string& prefix) {
  check_depth(patch);
  LoopSettings s = current;
  read_object(patch, prefix, settings_setters(s, scope));
  validate_or_throw(s, prefix);
  return s;
}

CommissioningConfig parse_commissioning(const json& j, const std::string& prefix) {
  CommissioningConfig c;
  read_object(j, prefix,
              {{"rest_s", number_into(c.rest_s)},
               {"ramp_v_per_s", number_into(c.ramp_v_per_s)},
               {"max_v", number_into(c.max_v)},
               {"move_rad", number_into(c.move_rad)},
               {"max_move_rad", number_into(c.max_move_rad)},
               {"settle_s", number_into(c.settle_s)},
               {"max_noise_rad", number_into(c.max_noise_rad)}});
  if (auto e = c.validate(prefix)) throw InputError(e->field, e->message);
  return c;
}

json to_json(const CommissioningResult& r) {
  auto number = [](double v) { return std::isfinite(v) ? json(v) : json(nullptr); };
  return {{"verdict", to_string(r.verdict)},
          {"rest_mean_rad", number(r.rest_mean_rad)},
          {"noise_rad", number(r.noise_rad)},
          {"threshold_rad", number(r.threshold_rad)},
          {"breakaway_pos_v", number(r.breakaway_pos_v)},
          {"breakaway_neg_v", number(r.breakaway_neg_v)},
          {"moved_pos_rad", number(r.moved_pos_rad)},
          {"moved_neg_rad", number(r.moved_neg_rad)},
          {"max_speed_rad_s", number(r.max_speed_rad_s)},
          {"duration_s", number(r.duration_s)}};
}

SimPlantSettings parse_plant_patch(const json& patch, const SimPlantSettings& current, const std::string& prefix) {
  SimPlantSettings p = current;
  // A preset replaces the whole plant first, whatever the key order; the other keys then change it.
  if (patch.is_object() && patch.contains("preset")) {
    const std::string field = prefix + "preset";
    const std::string name = get_string(patch["preset"], field);
    const auto preset = sim_plant_preset(name);
    if (!preset) throw InputError(field, field + " \"" + name + "\" must be " + sim_plant_preset_names());
    p = *preset;
  }
  auto motor_setters = [&p]() {
    return std::map<std::string, Setter>{{"La", number_into(p.motor.La)}, {"Ra", number_into(p.motor.Ra)},
                                         {"Jm", number_into(p.motor.Jm)}, {"Bm", number_into(p.motor.Bm)},
                                         {"Kb", number_into(p.motor.Kb)}, {"Km", number_into(p.motor.Km)}};
  };
  std::map<std::string, Setter> setters = motor_setters();  // flat motor keys are accepted too
  setters["motor"] = [&](const json& v, const std::string& f) { read_object(v, f + ".", motor_setters()); };
  setters["noise_std"] = number_into(p.noise_std);
  setters["quantization"] = number_into(p.quantization);
  setters["voltage_limit"] = number_into(p.voltage_limit);
  setters["load_torque"] = number_into(p.load_torque);
  setters["initial_angle"] = number_into(p.initial_angle);
  setters["friction"] = [&p](const json& v, const std::string& f) {
    read_object(v, f + ".",
                {{"coulomb", number_into(p.friction.coulomb)},
                 {"static", number_into(p.friction.static_torque)},
                 {"stribeck_speed", number_into(p.friction.stribeck_speed)}});
    // A coulomb without a static: breaking away takes at least as much as keeping moving.
    if (v.contains("coulomb") && !v.contains("static")) {
      p.friction.static_torque = std::max(p.friction.static_torque, p.friction.coulomb);
    }
  };
  setters["dead_zone"] = number_into(p.dead_zone);
  setters["backlash"] = number_into(p.backlash);
  setters["sensor_bias"] = number_into(p.sensor_bias);
  setters["sensor_dead_band"] = number_into(p.sensor_dead_band);
  setters["substep"] = number_into(p.substep);
  setters["preset"] = [](const json&, const std::string&) {};  // applied above
  setters["seed"] = [&p](const json& v, const std::string& f) {
    // Up to 2^64 - 1 (parsed JSON holds those as unsigned), or a non-negative signed integer
    // (a value built in code): get<int64_t>() alone would wrap the large ones negative.
    if (v.is_number_unsigned()) {
      p.seed = v.get<std::uint64_t>();
    } else if (v.is_number_integer() && v.get<std::int64_t>() >= 0) {
      p.seed = static_cast<std::uint64_t>(v.get<std::int64_t>());
    } else {
      throw InputError(f, f + " must be an integer >= 0");
    }
  };
  read_object(patch, prefix, setters);
  // Motor keys are reported under plant.motor. whichever form was used.
  if (auto error = p.validate(prefix)) throw InputError(error->field, error->message);
  return p;
}

namespace {

/// The dotted path of the value being parsed, for the duplicate-key error.
struct ParsePath {
  struct Frame {
    bool array = false;
    std::size_t index = 0;
    std::string key;
    std::set<std::string> keys;
  };
  std::vector<Frame> frames;

  [[nodiscard]] std::string field(const std::string& last_key) const {
    std::string out;
    for (std::size_t i = 0; i + 1 < frames.size(); ++i) {
      const Frame& f = frames[i];
      if (f.array) {
        out += '[';
        out += std::to_string(f.index);
        out += ']';
      } else {
        if (!out.empty()) out += '.';
        out += f.key;
      }
    }
    if (!out.empty()) out += '.';
    out += last_key;
    return out;
  }
  /// A value inside the innermost container is complete.
  void value_done() {
    if (!frames.empty() && frames.back().array) ++frames.back().index;
  }
};

/// The first pass over a text: depth and duplicate keys, building nothing. A SAX handler, not
/// nlohmann's parser callback: the callback parser's end_object scans the enclosing array for
/// discarded values, so an array of n objects took n^2 steps (400 000 events: 50 s).
class ShapeCheck {
 public:
  static constexpr int kMaxDepth = 32;
  bool too_deep = false;
  std::optional<std::string> duplicate;  ///< the first repeated key's path

  bool null() { return value(); }
  bool boolean(bool) { return value(); }
  bool number_integer(json::number_integer_t) { return value(); }
  bool number_unsigned(json::number_unsigned_t) { return value(); }
  bool number_float(json::number_float_t, const json::string_t&) { return value(); }
  bool string(json::string_t&) { return value(); }
  bool binary(json::binary_t&) { return value(); }
  bool start_object(std::size_t) { return start(false); }
  bool start_array(std::size_t) { return start(true); }
  bool end_object() { return end(); }
  bool end_array() { return end(); }
  bool key(json::string_t& key) {
    if (!deep_enough()) return false;
    // A repeated key would silently keep the last value: a form field could then override a
    // checked one. Refused, naming the key.
    if (!path_.frames.back().keys.insert(key).second) {
      duplicate = path_.field(key);
      return false;
    }
    path_.frames.back().key = key;
    return true;
  }
  template <class Exception>
  bool parse_error(std::size_t, const std::string&, const Exception&) {
    return false;  // the second pass, which builds the value, reports it
  }

 private:
  [[nodiscard]] bool deep_enough() {
    if (static_cast<int>(path_.frames.size()) > kMaxDepth) too_deep = true;
    return !too_deep;
  }
  bool value() {
    if (!deep_enough()) return false;
    path_.value_done();
    return true;
  }
  bool start(bool array) {
    if (!deep_enough()) return false;
    path_.frames.push_back({array, 0, {}, {}});
    return true;
  }
  bool end() {
    path_.frames.pop_back();
    path_.value_done();
    return true;
  }
  ParsePath path_;
};

}  // namespace

json parse_json_text(const std::string& text, const std::string& field) {
  ShapeCheck shape;
  json::sax_parse(text, &shape);
  if (shape.too_deep) throw InputError(field, "input nested deeper than " + std::to_string(ShapeCheck::kMaxDepth) + " levels");
  if (shape.duplicate) throw InputError(*shape.duplicate, "duplicate key " + *shape.duplicate + ": each key may appear once");
  json value;
  try {
    value = json::parse(text);
  } catch (const json::parse_error& e) {
    // "[json.exception.parse_error.101] parse error at line 1, column 2: ..." without the
    // library's tag, with the byte offset a client can point at.
    std::string message = e.what();
    if (const auto tag = message.find("] "); message.rfind("[json.exception", 0) == 0 && tag != std::string::npos) {
      message.erase(0, tag + 2);
    }
    throw InputError(field, "malformed JSON at byte " + std::to_string(e.byte) + ": " + message);
  } catch (const json::exception& e) {  // numbers out of range (1e400)
    std::string message = e.what();
    if (const auto tag = message.find("] "); message.rfind("[json.exception", 0) == 0 && tag != std::string::npos) {
      message.erase(0, tag + 2);
    }
    throw InputError(field, "malformed JSON: " + message);
  }
  return value;
}

json read_json_file(const std::string& path, const std::string& field) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw InputError(field, "cannot open " + path + ": " + std::strerror(errno));
  std::error_code type_error;
  if (std::filesystem::is_directory(path, type_error)) throw InputError(field, path + " is a directory, not a JSON file");
  // Bounded: `selftune run /dev/zero` grew without end (found by an adversarial session).
  constexpr std::size_t kMaxBytes = 64u << 20;
  std::string text;
  std::array<char, 1 << 16> chunk;
  while (in.read(chunk.data(), chunk.size()) || in.gcount() > 0) {
    text.append(chunk.data(), static_cast<std::size_t>(in.gcount()));
    if (text.size() > kMaxBytes) throw InputError(field, path + " is larger than 64 MiB: not an experiment or settings file");
  }
  try {
    return parse_json_text(text, field);
  } catch (const InputError& e) {
    throw InputError(field, path + ": " + e.what());
  }
}

json to_json(const MotorParams& m) {
  return {{"La", m.La}, {"Ra", m.Ra}, {"Jm", m.Jm}, {"Bm", m.Bm}, {"Kb", m.Kb}, {"Km", m.Km}};
}

json to_json(const SimPlantSettings& p) {
  return {{"motor", to_json(p.motor)},
          {"noise_std", p.noise_std},
          {"seed", p.seed},
          {"quantization", p.quantization},
          {"voltage_limit", p.voltage_limit},
          {"load_torque", p.load_torque},
          {"initial_angle", p.initial_angle},
          {"friction",
           {{"coulomb", p.friction.coulomb},
            {"static", p.friction.static_torque},
            {"stribeck_speed", p.friction.stribeck_speed}}},
          {"dead_zone", p.dead_zone},
          {"backlash", p.backlash},
          {"sensor_bias", p.sensor_bias},
          {"sensor_dead_band", p.sensor_dead_band},
          {"substep", p.substep}};
}

json to_json(const LoopSettings& s) {
  json theta0 = json::array();
  for (int i = 0; i < 2 * s.estimator.order; ++i) theta0.push_back(s.estimator.theta0[i]);
  return {
      {"sample_time", s.sample_time},
      {"setpoint", s.setpoint},
      {"mode", to_string(s.mode)},
      {"identification", s.identification},
      {"voltage_limit", s.voltage_limit},
      {"estimator",
       {{"order", s.estimator.order},
        {"method", to_string(s.estimator.method)},
        {"lambda", s.estimator.erls.lambda},
        {"delta", s.estimator.erls.delta},
        {"forgetting", to_string(s.estimator.erls.forgetting)},
        {"trace_bound_factor", s.estimator.erls.trace_bound_factor},
        {"iv_prefilter", s.estimator.iv_prefilter},
        {"theta0", theta0},
        {"freeze_on_low_excitation", s.estimator.freeze_on_low_excitation},
        {"excitation_threshold", s.estimator.excitation_threshold},
        {"excitation_over_noise", s.estimator.excitation_over_noise},
        {"excitation_window", s.estimator.excitation_window},
        {"freeze_after", s.estimator.freeze_after},
        {"resume_factor", s.estimator.resume_factor},
        {"freeze_on_no_response", s.estimator.freeze_on_no_response},
        {"response_window", s.estimator.response_window},
        {"friction_model", s.estimator.friction_model},
        {"offset_model", s.estimator.offset_model},
        {"motion_speed", s.estimator.motion_speed}}},
      {"prbs",
       {{"enabled", s.prbs.enabled},
        {"bits", s.prbs.config.bits},
        {"amplitude", s.prbs.auto_amplitude ? json("auto") : json(s.prbs.config.amplitude)},
        {"max_amplitude", s.prbs.max_amplitude},
        {"seed", s.prbs.config.seed},
        {"divider", s.prbs.config.divider}}},
      {"pd", {{"kp", s.pd.kp}, {"kd", s.pd.kd}, {"alpha", s.pd.alpha}}},
      {"pole_placement",
       {{"zeta", s.pole_placement.zeta},
        {"wn", s.pole_placement.wn},
        {"form", to_string(s.pole_placement.form)},
        {"min_rcond", s.pole_placement.min_rcond},
        {"observer_pole", s.pole_placement.observer_pole},
        {"friction_compensation", s.pole_placement.friction_compensation},
        {"hold_band", s.pole_placement.hold_band}}},
      {"supervisor",
       {{"gain_sign", s.supervisor.gain_sign},
        {"converge_window", s.supervisor.converge_window},
        {"converge_tolerance", s.supervisor.converge_tolerance},
        {"converge_max_std", s.supervisor.converge_max_std},
        {"robust_sigmas", s.supervisor.robust_sigmas},
        {"oscillation_band", s.supervisor.oscillation_band},
        {"reidentify", s.supervisor.reidentify},
        {"reidentify_timeout", s.supervisor.reidentify_timeout}}},
      {"safety",
       {{"position_min", s.safety.position_min},
        {"position_max", s.safety.position_max},
        {"max_rate", s.safety.max_rate},
        {"stuck_after", s.safety.stuck_after},
        {"runaway_after", s.safety.runaway_after}}},
  };
}

}  // namespace selftune
