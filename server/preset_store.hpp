#pragma once
// Named tuning presets, kept on the server (presets.json in the log folder) so that every
// browser sees the same ones: a preset is a partial settings object limited to what a tuner
// changes (pole placement zeta, wn, form, observer pole; estimator lambda and method; PD
// gains), validated against the current settings when saved. Applying one is a command like
// any other. One mutex; the file is written whole or not at all.

#include <nlohmann/json.hpp>

#include <filesystem>
#include <mutex>
#include <string>

#include "server/settings_store.hpp"

namespace selftune {

class PresetStore {
 public:
  static constexpr std::size_t kMaxPresets = 200;

  /// Reads presets.json if there is one (an unreadable file is reported, not fatal).
  PresetStore(std::filesystem::path log_dir, SettingsStore& settings);

  /// {"presets": [{"name", "settings", "saved_at"}, ...] by name, "error": string or null}.
  [[nodiscard]] nlohmann::json list() const;
  /// PUT: creates or replaces. Throws InputError (bad name or settings: nothing changed) or
  /// StorageError (not saved: nothing changed). Returns the preset.
  nlohmann::json put(const std::string& name, const nlohmann::json& settings);
  /// DELETE. Throws NotFoundError or StorageError.
  void remove(const std::string& name);

 private:
  void save_locked(const nlohmann::json& presets) const;

  const std::filesystem::path path_;
  SettingsStore& settings_;
  mutable std::mutex mutex_;
  nlohmann::json presets_ = nlohmann::json::object();  ///< name -> {"settings", "saved_at"}
  std::string error_;  ///< the file could not be read
};

}  // namespace selftune
