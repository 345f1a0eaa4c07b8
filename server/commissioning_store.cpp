#include "server/commissioning_store.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <fstream>

#include "server/iso_time.hpp"

namespace selftune {

using nlohmann::json;
namespace fs = std::filesystem;

std::string fingerprint_of(const std::string& text) {
  std::uint64_t h = 1469598103934665603ull;
  for (unsigned char c : text) {
    h ^= c;
    h *= 1099511628211ull;
  }
  char out[17];
  std::snprintf(out, sizeof out, "%016llx", static_cast<unsigned long long>(h));
  return out;
}

CommissioningStore::CommissioningStore(fs::path log_dir, std::string fingerprint, bool required,
                                       SettingsStore& settings)
    : path_(std::move(log_dir) / "commissioning.json"),
      fingerprint_(std::move(fingerprint)),
      required_(required),
      settings_(settings) {
  try {
    std::ifstream in(path_);
    if (in) {
      json stored = json::parse(in);
      if (stored.value("fingerprint", "") == fingerprint_) {
        last_ = stored;
        passed_ = stored.at("result").at("verdict") == "passed";
      }
    }
  } catch (const std::exception&) {
    // Unreadable: as if never commissioned; the next check writes a new file.
  }
  settings_.set_commissioned(passed_);
}

void CommissioningStore::store_locked(const CommissioningResult& result) {
  json entry = {{"fingerprint", fingerprint_}, {"time", iso_now()}, {"result", to_json(result)}};
  last_ = entry;
  // Whole or not at all, as the run metadata: a temporary file, fsync, rename.
  const fs::path tmp = path_.string() + ".tmp";
  const std::string text = entry.dump(2) + "\n";
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  bool ok = fd >= 0 && ::write(fd, text.data(), text.size()) == static_cast<ssize_t>(text.size()) && ::fsync(fd) == 0;
  const int error = errno;
  if (fd >= 0) ::close(fd);
  ok = ok && ::rename(tmp.c_str(), path_.c_str()) == 0;
  if (ok) {
    error_.clear();
  } else {
    ::unlink(tmp.c_str());
    error_ = std::string("commissioning.json: ") + std::strerror(error ? error : errno);
  }
}

void CommissioningStore::observe(const std::vector<LoopRecord>& records) {
  std::optional<bool> unlock;
  {
    std::lock_guard lock(mutex_);
    for (const auto& r : records) {
      const CommissioningResult& c = r.commissioning;
      running_ = c.verdict == CommissioningVerdict::running;
      // Each check once, when it ends (one started in a fault ends in the same sample).
      if (running_ || c.verdict == CommissioningVerdict::none || c.id == stored_id_) continue;
      stored_id_ = c.id;
      store_locked(c);
      // The latest check decides, except one that was stopped before it could.
      if (c.verdict != CommissioningVerdict::aborted) {
        passed_ = c.verdict == CommissioningVerdict::passed;
        unlock = passed_;
      }
    }
  }
  if (unlock) settings_.set_commissioned(*unlock);
}

json CommissioningStore::state() const {
  std::lock_guard lock(mutex_);
  return {{"required", required_},
          {"passed", passed_},
          {"running", running_},
          {"last", last_},
          {"fingerprint", fingerprint_},
          {"error", error_.empty() ? json(nullptr) : json(error_)}};
}

}  // namespace selftune
