#pragma once
// The commissioning check's result for this rig: seen by the publisher when the loop ends a
// check, kept under this part's one lock, written beside the logs (commissioning.json) with
// the fingerprint of the configuration it was made with, and read back at start-up so that
// a rig commissioned once is not asked again until its wiring settings change. A passed
// check unlocks the controllers in the settings store (called with this lock released).

#include <nlohmann/json.hpp>

#include <filesystem>
#include <mutex>
#include <string>
#include <vector>

#include "server/rt_loop.hpp"
#include "server/settings_store.hpp"

namespace selftune {

class CommissioningStore {
 public:
  /// `fingerprint` identifies the configuration (driver settings, gain sign); a stored result
  /// with another fingerprint does not count. `required`: hardware, where modes other than off
  /// wait for a pass.
  CommissioningStore(std::filesystem::path log_dir, std::string fingerprint, bool required, SettingsStore& settings);

  /// From the publisher.
  void observe(const std::vector<LoopRecord>& records);
  /// {"required", "passed", "running", "last": {"verdict", ..., "time", "file"} or null, "error"}
  [[nodiscard]] nlohmann::json state() const;

 private:
  void store_locked(const CommissioningResult& result);

  const std::filesystem::path path_;
  const std::string fingerprint_;
  const bool required_;
  SettingsStore& settings_;

  mutable std::mutex mutex_;
  bool running_ = false;
  std::uint32_t stored_id_ = 0;  ///< the last check written
  bool passed_ = false;
  nlohmann::json last_;  ///< null until a check ends (or one is read from the file)
  std::string error_;    ///< the file could not be written
};

/// FNV-1a of `text`, as 16 hex digits: a stable fingerprint across runs and machines.
std::string fingerprint_of(const std::string& text);

}  // namespace selftune
