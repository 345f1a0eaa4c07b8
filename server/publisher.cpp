#include "server/publisher.hpp"

#include <algorithm>
#include <chrono>
#include <iostream>
#include <memory>

namespace selftune {

void Publisher::start() {
  running_ = true;
  thread_ = std::thread([this] { main(); });
}

void Publisher::stop() {
  running_ = false;
  if (thread_.joinable()) thread_.join();
}

void Publisher::main() {
  std::vector<LoopRecord> batch;
  batch.reserve(parts_.loop.records().capacity());
  const auto interval = std::chrono::duration_cast<std::chrono::steady_clock::duration>(
      std::chrono::duration<double>(1.0 / parts_.publish_hz));
  auto next = std::chrono::steady_clock::now();
  // An experiment's events are queued when the record of the sample before each arrives: a
  // round just after that sample, besides the regular ones, has each in time for its own sample
  // at any rate (the loop has a period minus the margin to take it).
  const auto margin = std::chrono::nanoseconds(
      std::min<std::int64_t>(200'000, static_cast<std::int64_t>(parts_.loop.options().period_s * 0.25e9)));
  bool extra_round = false;
  for (;;) {
    const bool last_round = !running_.load();
    try {
      round(batch);
    } catch (const std::exception& e) {
      // A bug in a part, or memory exhausted: this batch is lost to the stream and the log,
      // never the loop (which does not depend on this thread).
      if (errors_.fetch_add(1) < 10) std::cerr << "selftune: publisher: " << e.what() << "\n";
    } catch (...) {
      if (errors_.fetch_add(1) < 10) std::cerr << "selftune: publisher: unknown error\n";
    }
    batch.clear();
    if (last_round) break;

    const auto now = std::chrono::steady_clock::now();
    if (!extra_round) {
      next += interval;
      if (next < now) next = now;  // after a stall, no burst of catch-up rounds
    }
    auto wake = next;
    extra_round = false;
    if (const auto due = parts_.runs.next_event_due_ns()) {
      const std::chrono::steady_clock::time_point at{std::chrono::nanoseconds(*due) + margin};
      // Only ahead: a sample already past (a late loop) is the regular round's.
      if (at > now && at < next) {
        wake = at;
        extra_round = true;
      }
    }
    std::this_thread::sleep_until(wake);
  }
}

void Publisher::round(std::vector<LoopRecord>& batch) {
  parts_.runs.expire_waiters();  // a wait on a run ends on time even when no sample comes
  LoopRecord record;
  while (parts_.loop.records().pop(record)) batch.push_back(record);
  // A STOP the loop applied between samples is acknowledged without waiting for a sample.
  const std::uint64_t early = parts_.early_acks ? parts_.loop.early_applied_seq() : 0;
  const auto now = std::chrono::steady_clock::now();
  const bool status_due = now - last_status_sent_ >= std::chrono::duration<double>(parts_.status_interval_s);
  if (batch.empty()) {
    last_applied_ = std::max(last_applied_, early);
    parts_.settings.applied(last_applied_);  // also expires acknowledgements that waited too long
    // A slow loop (a period of 1 s) still gets its status event on time.
    if (status_due) {
      last_status_sent_ = now;
      parts_.hub.broadcast(StreamEvent::make("status", parts_.status_json()));
    }
    return;
  }
  // A fault latches a STOP: clearing the fault must not restart the motor by itself. Latched
  // before the state shows the fault, so that no reader sees one without the other.
  for (const auto& r : batch) {
    if (r.faults_entered != last_faults_entered_) {
      parts_.settings.stop(std::string("fault: ") + to_string(r.fault));
      last_faults_entered_ = r.faults_entered;
    }
  }
  const LoopRecord& newest = batch.back();
  parts_.settings.set_fault(newest.health == LoopHealth::fault ? std::optional<std::string>(to_string(newest.fault))
                                                               : std::nullopt);
  parts_.status.update(batch);
  parts_.runs.observe(batch, parts_.settings.snapshot());
  parts_.commissioning.observe(batch);
  parts_.history.append(batch);
  parts_.hub.broadcast(StreamEvent::make("samples", samples_json(batch, parts_.monotonic_to_wall_ns, parts_.instance)));
  last_applied_ = std::max(batch.back().applied_seq, early);
  parts_.settings.applied(last_applied_);
  // A status event whenever something a user watches changes state, and at least once per
  // status interval.
  std::string signature = status_signature(batch.back());
  if (signature != last_status_ || status_due) {
    last_status_ = std::move(signature);
    last_status_sent_ = now;
    parts_.hub.broadcast(StreamEvent::make("status", parts_.status_json()));
  }
}

}  // namespace selftune
