#pragma once
// The real-time thread of `selftune serve`: SelfTuningLoop at the sample period on the wall
// clock, absolute deadlines on CLOCK_MONOTONIC, every period measured, faults put the output
// at 0 V. It never blocks on anything but the driver and its own sleep: commands arrive
// through a queue it only try_locks, records leave through a preallocated SPSC ring.

#include <pthread.h>

#include <array>
#include <atomic>
#include <cstdint>
#include <mutex>
#include <string>
#include <vector>

#include "core/commissioning.hpp"
#include "core/loop.hpp"
#include "core/safety_monitor.hpp"
#include "drivers/driver.hpp"
#include "drivers/driver.hpp"
#include "drivers/sim/sim_motor.hpp"
#include "server/spsc_ring.hpp"

namespace selftune {

/// A validated command for the real-time thread (plain data, copied through the queue).
struct RtCommand {
  std::uint64_t seq = 0;  ///< increasing; the records report the last one applied
  LoopCommand loop;
  bool has_plant = false;  ///< simulator only
  SimPlantSettings plant;
  bool clear_fault = false;
  bool start_commissioning = false;  ///< run the commissioning check (the loop is in mode off)
  CommissioningConfig commissioning;
  // Fault injection, simulator only.
  bool has_sensor_fault = false;
  SensorFault sensor_fault = SensorFault::none;
  std::int64_t stall_ns = 0;  ///< the loop sleeps this long inside the next sample
};

enum class LoopHealth : std::uint8_t { running, fault };

const char* to_string(LoopHealth health);

/// What the real-time thread reports for every sample.
struct LoopRecord {
  Sample sample;
  std::int64_t monotonic_ns = 0;     ///< CLOCK_MONOTONIC at the measurement
  std::int64_t wake_latency_ns = 0;  ///< wake-up time minus the deadline: the jitter
  std::int64_t compute_ns = 0;       ///< read + step + write
  std::uint32_t missed_deadlines = 0;  ///< deadlines skipped after this sample
  std::uint64_t applied_seq = 0;
  LoopHealth health = LoopHealth::running;
  FaultReason fault = FaultReason::none;
  IoStatus io = IoStatus::ok;  ///< the driver status behind a sensor or actuator fault
  int io_errno = 0;            ///< and the system error behind it, when the driver knows it
  int plant_exit_status = -1;  ///< a child-process plant that has ended: its waitpid() status
  CommissioningResult commissioning;  ///< the check's state: running, or the last verdict
  /// Faults entered since the loop started: a fault that comes back in the very sample its
  /// clear_fault was applied never shows a running record, yet is a new fault to latch.
  std::uint32_t faults_entered = 0;
};

struct RtOptions {
  double period_s = 0.05;
  /// Fault after this many consecutive overrunning samples, or one stall of this many periods.
  int max_consecutive_overruns = 3;
  bool try_realtime = true;  ///< SCHED_FIFO and mlockall when the process may
  int priority = 80;         ///< SCHED_FIFO priority
  /// CPU the loop thread is pinned to (-1: not pinned). serve pins it to the last CPU and keeps
  /// its other threads off that CPU, so HTTP and stream work cannot queue behind it.
  int cpu = -1;
  std::size_t ring_capacity = 1 << 13;
  /// Simulator only: this many first samples run in virtual time, back to back (pausing only
  /// while the publisher empties the ring), then the loop keeps the wall clock.
  std::int64_t fast_forward_samples = 0;
};

/// What start() managed to get from the OS.
struct RealtimeStatus {
  bool sched_fifo = false;
  bool memory_locked = false;
  int cpu = -1;  ///< the CPU the loop is pinned to, -1 if none
  std::vector<std::string> warnings;  ///< one line each, printed at start-up
};

class RealtimeLoop {
 public:
  /// Plant and sensor-fault commands reach the driver's simulation(), if it has one.
  RealtimeLoop(const LoopSettings& settings, Driver& driver, const RtOptions& options);
  ~RealtimeLoop();
  RealtimeLoop(const RealtimeLoop&) = delete;
  RealtimeLoop& operator=(const RealtimeLoop&) = delete;

  /// Activates the driver and starts the thread. Throws DriverError if activation fails.
  RealtimeStatus start();
  /// Stops the thread; the driver is left deactivated at 0 V. Idempotent.
  void stop();

  /// From any thread. False when the queue is full (the command is not taken).
  bool submit(const RtCommand& command);
  /// From any thread, for a STOP that found the queue full: mode off is applied right after
  /// every command queued so far, in the same sample, and reported as command `seq`.
  void force_off(std::uint64_t seq);
  /// Last resort (std::terminate, a fatal signal): stops the loop and writes 0 V from the
  /// calling thread. Never throws; the thread is not joined.
  void emergency_stop() noexcept;
  /// From any thread, after submitting a STOP: the loop thread takes its commands now, between
  /// two samples, and writes 0 V at once instead of at the next sample (a period of 1 s is a
  /// second of motion). Never blocks.
  void wake_for_stop();
  /// The newest command applied between samples by such a wake-up (0: none).
  [[nodiscard]] std::uint64_t early_applied_seq() const { return early_applied_seq_.load(std::memory_order_acquire); }
  /// The consumer side of the records (one consumer: the publisher).
  SpscRing<LoopRecord>& records() { return ring_; }

  [[nodiscard]] bool running() const { return running_.load(); }
  [[nodiscard]] std::uint64_t dropped_records() const { return dropped_records_.load(); }
  [[nodiscard]] const RtOptions& options() const { return options_; }

 private:
  static void* thread_main(void* self);
  void run();
  void sleep_until(std::int64_t deadline_ns);
  void stop_between_samples();
  void drain_commands();

  AnyLoop loop_;
  Driver& driver_;
  PlantSimulation* sim_;  ///< driver_.simulation(): null on hardware
  RtOptions options_;
  SpscRing<LoopRecord> ring_;

  static constexpr std::size_t kQueueCapacity = 64;
  std::mutex queue_mutex_;  ///< producers lock it; the real-time side only try_locks
  std::array<RtCommand, kQueueCapacity> queue_{};
  std::size_t queue_size_ = 0;
  std::uint64_t force_off_seq_ = 0;  ///< under queue_mutex_; 0: none pending

  pthread_t thread_{};
  bool thread_started_ = false;
  std::atomic<bool> running_{false};
  std::atomic<std::uint64_t> dropped_records_{0};
  std::atomic<std::int64_t> stall_ns_{0};
  std::atomic<std::uint32_t> wake_word_{0};  ///< bumped by wake_for_stop(); the futex word
  std::uint32_t stop_seen_ = 0;              ///< loop thread: the last value of wake_word_ acted on
  std::atomic<std::uint64_t> early_applied_seq_{0};

  // Real-time thread state.
  std::uint64_t applied_seq_ = 0;
  SafetyMonitor safety_;  ///< the safety checks and the fault latch, as `selftune run` has them
  IoStatus fault_io_ = IoStatus::ok;  ///< the driver status behind a sensor_read or actuator_write fault
  int fault_errno_ = 0;
  int consecutive_overruns_ = 0;
  CommissioningCheck check_;
};

}  // namespace selftune
