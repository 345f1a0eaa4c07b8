#include "server/preset_store.hpp"

#include <fstream>

#include "server/atomic_file.hpp"
#include "server/iso_time.hpp"
#include "server/json_settings.hpp"

namespace selftune {

using nlohmann::json;

namespace {

/// What a preset may hold: the tuner's settings, nothing that moves the motor by itself (no
/// setpoint, mode or PRBS) and nothing of the rig (limits, safety).
const std::map<std::string, std::vector<std::string>> kAllowed = {
    {"pole_placement", {"zeta", "wn", "form", "observer_pole"}},
    {"estimator", {"lambda", "method"}},
    {"pd", {"kp", "kd", "alpha"}},
};

void check_name(const std::string& name) {
  const bool ok = !name.empty() && name.size() <= 64 && name.front() != ' ' && name.back() != ' ' &&
                  std::all_of(name.begin(), name.end(), [](char c) {
                    return std::isalnum(static_cast<unsigned char>(c)) || c == ' ' || c == '_' || c == '-' || c == '.';
                  });
  if (!ok) {
    throw InputError("name", "a preset's name is 1 to 64 letters, digits, spaces, _ - or ., not starting or ending "
                             "with a space");
  }
}

void check_shape(const json& settings) {
  if (!settings.is_object() || settings.empty()) {
    throw InputError("settings", "a preset is an object of settings, e.g. {\"pole_placement\": {\"zeta\": 0.8, \"wn\": 3}}");
  }
  for (const auto& [section, body] : settings.items()) {
    const auto allowed = kAllowed.find(section);
    if (allowed == kAllowed.end()) {
      throw InputError(section, section + " cannot be in a preset (only pole_placement, estimator, pd)");
    }
    if (!body.is_object() || body.empty()) throw InputError(section, section + " must be an object with a setting");
    for (const auto& [key, value] : body.items()) {
      if (std::find(allowed->second.begin(), allowed->second.end(), key) == allowed->second.end()) {
        throw InputError(section + "." + key, section + "." + key + " cannot be in a preset");
      }
    }
  }
}

}  // namespace

PresetStore::PresetStore(std::filesystem::path log_dir, SettingsStore& settings)
    : path_(std::move(log_dir) / "presets.json"), settings_(settings) {
  std::error_code ec;
  if (!std::filesystem::exists(path_, ec)) return;
  try {
    std::ifstream in(path_);
    json file = json::parse(in);
    if (!file.is_object() || !file.contains("presets") || !file["presets"].is_object()) {
      throw std::runtime_error("not a presets file");
    }
    // Each entry as put() would have stored it, or left out: a file edited by hand (or damaged)
    // must not break the list.
    std::size_t dropped = 0;
    for (const auto& [name, preset] : file["presets"].items()) {
      try {
        check_name(name);
        if (!preset.is_object() || !preset.contains("settings")) throw std::runtime_error("no settings");
        check_shape(preset["settings"]);
        presets_[name] = {{"settings", preset["settings"]},
                          {"saved_at", preset.contains("saved_at") && preset["saved_at"].is_string() ? preset["saved_at"] : json(nullptr)}};
      } catch (const std::exception&) {
        ++dropped;
      }
    }
    if (dropped > 0) {
      error_ = std::to_string(dropped) + " preset(s) in " + path_.string() +
               " are not valid presets and are left out; the file is rewritten at the next save";
    }
  } catch (const std::exception& e) {
    error_ = "cannot read " + path_.string() + " (" + e.what() + "): it is replaced at the next save";
  }
}

json PresetStore::list() const {
  std::lock_guard lock(mutex_);
  json out = json::array();
  for (const auto& [name, preset] : presets_.items()) {
    out.push_back({{"name", name}, {"settings", preset["settings"]}, {"saved_at", preset["saved_at"]}});
  }
  return {{"presets", out}, {"error", error_.empty() ? json(nullptr) : json(error_)}};
}

json PresetStore::put(const std::string& name, const json& settings) {
  check_name(name);
  check_shape(settings);
  // Valid now, as a command would be (wn below pi / Ts, zeta in range, ...).
  const auto snapshot = settings_.snapshot();
  parse_command(settings, snapshot.settings, snapshot.plant ? &*snapshot.plant : nullptr, SettingsScope::live);
  std::lock_guard lock(mutex_);
  if (!presets_.contains(name) && presets_.size() >= kMaxPresets) {
    throw InputError("name", "there are " + std::to_string(kMaxPresets) + " presets already: delete one first");
  }
  json next = presets_;
  next[name] = {{"settings", settings}, {"saved_at", iso_now()}};
  save_locked(next);
  presets_ = std::move(next);
  error_.clear();
  return {{"name", name}, {"settings", settings}, {"saved_at", presets_[name]["saved_at"]}};
}

void PresetStore::remove(const std::string& name) {
  std::lock_guard lock(mutex_);
  if (!presets_.contains(name)) throw NotFoundError("no preset \"" + name + "\"");
  json next = presets_;
  next.erase(name);
  save_locked(next);
  presets_ = std::move(next);
}

void PresetStore::save_locked(const json& presets) const {
  std::error_code ec;
  std::filesystem::create_directories(path_.parent_path(), ec);
  write_file_atomically(path_, json{{"presets", presets}}.dump(2) + "\n", "presets not saved:");
}

}  // namespace selftune
