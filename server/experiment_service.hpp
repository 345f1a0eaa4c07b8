#pragma once
// Experiments uploaded from the dashboard (POST /api/experiments), run in virtual time on the
// server as `selftune run` would, one at a time, on a thread of their own (never an HTTP
// thread, never the loop's): the live loop runs on meanwhile, untouched. The answer is the
// run's summary and its CSV log, which the dashboard opens in the log viewer.
//
// Simulator experiments only: an uploaded file naming an external plant would make the server
// start the program it names. And bounded, so that one upload cannot take the machine.

#include <nlohmann/json.hpp>

#include <atomic>
#include <functional>
#include <mutex>
#include <thread>

namespace selftune {

class ExperimentService {
 public:
  static constexpr std::int64_t kMaxSamples = 200000;

  ExperimentService() = default;
  ~ExperimentService();
  ExperimentService(const ExperimentService&) = delete;
  ExperimentService& operator=(const ExperimentService&) = delete;

  /// Validates `document` now (throws InputError naming the field, or BusyError while another
  /// runs), then runs it; `done` gets {"name", "summary", "samples", "csv"} or, if the run
  /// itself failed, {"error"}, from the service's thread.
  void start(const nlohmann::json& document, std::function<void(nlohmann::json)> done);

  /// Ends a running experiment between samples and waits for its thread. Idempotent.
  void shutdown();

 private:
  std::mutex mutex_;
  std::thread worker_;
  std::atomic<bool> busy_{false};
  std::atomic<int> stop_{0};
};

}  // namespace selftune
