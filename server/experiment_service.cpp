#include "server/experiment_service.hpp"

#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "core/error.hpp"
#include "server/csv_log.hpp"
#include "server/experiment.hpp"
#include "server/json_settings.hpp"
#include "server/runner.hpp"

namespace selftune {

using nlohmann::json;

ExperimentService::~ExperimentService() { shutdown(); }

void ExperimentService::shutdown() {
  stop_ = 1;
  std::lock_guard lock(mutex_);
  if (worker_.joinable()) worker_.join();
}

void ExperimentService::start(const json& document, std::function<void(json)> done) {
  if (document.is_object() && document.contains("plant") && document["plant"].is_object() &&
      document["plant"].contains("external")) {
    throw InputError("plant.external", "plant.external: an uploaded experiment runs on the simulator only (the server "
                                       "would start the program it names); run it with selftune run");
  }
  Experiment ex = parse_experiment(document);
  const double samples = std::round(ex.duration / ex.settings.sample_time) + 1;
  if (samples > static_cast<double>(kMaxSamples)) {
    throw InputError("duration", "duration " + detail::format_value(ex.duration) + " s at " +
                                     detail::format_value(ex.settings.sample_time) + " s is " +
                                     detail::format_value(samples) + " samples; from the dashboard at most " +
                                     std::to_string(kMaxSamples) + " (run longer ones with selftune run)");
  }
  std::lock_guard lock(mutex_);
  if (busy_.exchange(true)) throw BusyError("an experiment is running already: one at a time");
  if (worker_.joinable()) worker_.join();  // the last one's thread, finished
  stop_ = 0;
  worker_ = std::thread([this, ex = std::move(ex), done = std::move(done)] {
    json result;
    // The log goes through the same writer as `selftune run --csv`, to a private file.
    char path[] = "/tmp/selftune-experiment-XXXXXX.csv";
    const int fd = mkstemps(path, 4);
    try {
      if (fd < 0) throw StorageError(std::string("cannot create a temporary log: ") + std::strerror(errno));
      ::close(fd);
      std::vector<std::string> comments = {std::string("selftune ") + SELFTUNE_VERSION + " experiment from the dashboard",
                                           "experiment: " + (ex.name.empty() ? std::string("(unnamed)") : ex.name),
                                           "settings: " + to_json(ex.settings).dump(),
                                           "plant: " + to_json(ex.plant).dump()};
      CsvLog log(path, ex.settings.estimator.order, comments, CsvLog::Open::replace);
      const RunSummary summary = run_experiment(ex, [&log](const Sample& s) { log.write(s); }, &stop_);
      if (log.close() != 0) throw StorageError("the experiment's log: " + log.error_text());
      std::ifstream in(path);
      std::stringstream text;
      text << in.rdbuf();
      result = {{"name", ex.name}, {"summary", to_json(summary)}, {"samples", summary.samples}, {"csv", text.str()}};
    } catch (const std::exception& e) {
      result = {{"error", e.what()}};
    }
    ::unlink(path);
    busy_ = false;
    done(std::move(result));
  });
}

}  // namespace selftune
