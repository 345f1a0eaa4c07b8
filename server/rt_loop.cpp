#include "server/rt_loop.hpp"

#include <linux/futex.h>
#include <sys/mman.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <ctime>

namespace selftune {

const char* to_string(LoopHealth health) { return health == LoopHealth::running ? "running" : "fault"; }

namespace {

std::int64_t now_ns() {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

timespec to_timespec(std::int64_t ns) {
  timespec ts{};
  ts.tv_sec = static_cast<time_t>(ns / 1'000'000'000);
  ts.tv_nsec = static_cast<long>(ns % 1'000'000'000);
  return ts;
}

}  // namespace

RealtimeLoop::RealtimeLoop(const LoopSettings& settings, Driver& driver, const RtOptions& options)
    : loop_(settings),
      driver_(driver),
      sim_(driver.simulation()),
      options_(options),
      ring_(options.ring_capacity),
      safety_(options.period_s) {}

RealtimeLoop::~RealtimeLoop() { stop(); }

RealtimeStatus RealtimeLoop::start() {
  RealtimeStatus status;
  driver_.activate();
  running_ = true;

  // Lock before the loop thread exists: locking later walks every mapping under the mmap lock
  // while the running loop's first page faults wait for it (tens of milliseconds of stall at
  // start-up). MCL_FUTURE for as long as it takes to create the thread, so that its stack
  // arrives locked and populated; the HTTP threads' stacks created later stay unlocked.
  bool locked = false;
  int lock_errno = 0;
  if (options_.try_realtime) {
    locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
    lock_errno = errno;
  }

  pthread_attr_t attr;
  pthread_attr_init(&attr);
  pthread_attr_setstacksize(&attr, 1 << 20);  // small and locked: no page faults in the loop
  if (options_.cpu >= 0) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(options_.cpu, &set);
    if (pthread_attr_setaffinity_np(&attr, sizeof set, &set) == 0) status.cpu = options_.cpu;
  }
  int error = EPERM;
  if (options_.try_realtime) {
    sched_param param{};
    param.sched_priority = options_.priority;
    pthread_attr_setinheritsched(&attr, PTHREAD_EXPLICIT_SCHED);
    pthread_attr_setschedpolicy(&attr, SCHED_FIFO);
    pthread_attr_setschedparam(&attr, &param);
    error = pthread_create(&thread_, &attr, &RealtimeLoop::thread_main, this);
    status.sched_fifo = error == 0;
  }
  if (error != 0) {
    if (options_.try_realtime) {
      status.warnings.push_back(std::string("warning: SCHED_FIFO not permitted (") + std::strerror(error) +
                                "): the loop runs at normal priority; expect more jitter");
    }
    pthread_attr_setinheritsched(&attr, PTHREAD_INHERIT_SCHED);
    error = pthread_create(&thread_, &attr, &RealtimeLoop::thread_main, this);
  }
  pthread_attr_destroy(&attr);
  if (error != 0) {
    running_ = false;
    driver_.deactivate();
    throw DriverError(std::string("cannot start the loop thread: ") + std::strerror(error));
  }
  thread_started_ = true;
  pthread_setname_np(thread_, "selftune-rt");

  if (locked) {
    mlockall(MCL_CURRENT);  // ends MCL_FUTURE; the pages locked so far stay locked
    status.memory_locked = true;
  } else if (options_.try_realtime) {
    status.warnings.push_back(std::string("warning: mlockall not permitted (") + std::strerror(lock_errno) +
                              "): page faults may delay the loop");
  }
  return status;
}

void RealtimeLoop::stop() {
  running_ = false;
  if (thread_started_) {
    pthread_join(thread_, nullptr);
    thread_started_ = false;
  }
  driver_.deactivate();
}

bool RealtimeLoop::submit(const RtCommand& command) {
  std::lock_guard lock(queue_mutex_);
  if (queue_size_ == kQueueCapacity) return false;
  queue_[queue_size_++] = command;
  return true;
}

void RealtimeLoop::force_off(std::uint64_t seq) {
  std::lock_guard lock(queue_mutex_);
  force_off_seq_ = std::max(force_off_seq_, seq);
}

void RealtimeLoop::emergency_stop() noexcept {
  running_ = false;
  driver_.write(0.0);
  driver_.deactivate();
}

void RealtimeLoop::wake_for_stop() {
  wake_word_.fetch_add(1, std::memory_order_release);
  syscall(SYS_futex, &wake_word_, FUTEX_WAKE_PRIVATE, 1, nullptr, nullptr, 0);
}

void RealtimeLoop::sleep_until(std::int64_t deadline) {
  // A futex wait with an absolute CLOCK_MONOTONIC timeout: the same timer as clock_nanosleep,
  // but a STOP can end it early. The sample itself still runs at the deadline.
  const timespec wake_at = to_timespec(deadline);
  for (;;) {
    const std::uint32_t seen = wake_word_.load(std::memory_order_acquire);
    if (seen != stop_seen_) {
      stop_seen_ = seen;
      stop_between_samples();
    }
    const long r = syscall(SYS_futex, &wake_word_, FUTEX_WAIT_BITSET_PRIVATE, seen, &wake_at, nullptr,
                           FUTEX_BITSET_MATCH_ANY);
    if (r != 0 && errno == ETIMEDOUT) return;
    if (now_ns() >= deadline) return;
    // Woken (or EINTR, EAGAIN): look at the word again.
  }
}

void RealtimeLoop::stop_between_samples() {
  // The commands go to the loop now (it steps at the deadline as always); if they leave it
  // off, 0 V goes out now rather than a whole period later.
  drain_commands();
  if (safety_.faulted() || loop_.settings().mode == Mode::off) {
    driver_.write(0.0);
    early_applied_seq_.store(applied_seq_, std::memory_order_release);
  }
}

void* RealtimeLoop::thread_main(void* self) {
  static_cast<RealtimeLoop*>(self)->run();
  return nullptr;
}

void RealtimeLoop::drain_commands() {
  std::unique_lock lock(queue_mutex_, std::try_to_lock);
  if (!lock.owns_lock()) return;  // a producer holds it: take the commands next sample
  for (std::size_t i = 0; i < queue_size_; ++i) {
    const RtCommand& c = queue_[i];
    check_.abort();  // any command ends a running check at 0 V: a STOP above all
    loop_.apply(c.loop);
    if (c.has_plant && sim_ != nullptr) sim_->set_plant(c.plant);
    if (c.has_sensor_fault && sim_ != nullptr) sim_->set_sensor_fault(c.sensor_fault);
    if (c.stall_ns > 0) stall_ns_.store(c.stall_ns);
    if (c.clear_fault) {
      safety_.clear();  // forgets the last reading too: a jump across the fault is not a new fault
      fault_io_ = IoStatus::ok;
      fault_errno_ = 0;
      consecutive_overruns_ = 0;
    }
    if (c.start_commissioning) {
      const LoopSettings& settings = loop_.settings();
      check_.start(c.commissioning, options_.period_s, settings.voltage_limit, settings.supervisor.gain_sign);
    }
    applied_seq_ = c.seq;
  }
  queue_size_ = 0;
  // Inside the same critical section as the queue: nothing queued after the STOP can be
  // applied before it.
  if (force_off_seq_ != 0) {
    check_.abort();
    LoopCommand off{loop_.settings(), false};
    off.settings.mode = Mode::off;
    loop_.apply(off);
    applied_seq_ = std::max(applied_seq_, force_off_seq_);
    force_off_seq_ = 0;
  }
}

void RealtimeLoop::run() {
  const auto period_ns = static_cast<std::int64_t>(std::llround(options_.period_s * 1e9));
  std::int64_t deadline = now_ns() + period_ns;
  std::int64_t fast_left = sim_ != nullptr ? options_.fast_forward_samples : 0;
  while (running_.load(std::memory_order_relaxed)) {
    const bool fast = fast_left > 0;
    if (fast) {
      --fast_left;
      // Not real time yet: wait for the publisher rather than drop records.
      while (ring_.size() > ring_.capacity() / 2 && running_.load(std::memory_order_relaxed)) {
        const timespec pause{0, 1'000'000};
        nanosleep(&pause, nullptr);
      }
      deadline = now_ns();
    } else {
      sleep_until(deadline);
    }
    const std::int64_t woke = now_ns();

    drain_commands();
    LoopRecord record;
    record.monotonic_ns = woke;
    record.wake_latency_ns = woke - deadline;

    const Reading reading = driver_.read();
    const bool read_ok = reading.status == IoStatus::ok && std::isfinite(reading.value);
    const double y = read_ok ? reading.value : NAN;
    const SafetyConfig& safety = loop_.settings().safety;
    if (safety_.check_reading(y, safety) == FaultReason::sensor_read) {
      fault_io_ = reading.status == IoStatus::ok ? IoStatus::not_finite : reading.status;
      fault_errno_ = reading.status == IoStatus::io_error ? driver_.last_error() : 0;
    }
    if (safety_.faulted()) check_.abort();
    const bool checking = check_.running();
    record.sample = loop_.step(y, safety_.faulted() || checking);
    if (safety_.check_output(record.sample, safety)) {
      record.sample.held = true;  // a stuck fault: this sample already goes out at 0 V (below)
    }
    const bool faulted = safety_.faulted();
    double u = faulted ? 0.0 : record.sample.u;
    if (checking && !faulted) {
      u = check_.step(y);  // y is finite: a bad reading is a fault, which aborted the check
      record.sample.commissioning = true;
      record.sample.held = false;
    }
    record.sample.u = u;
    const IoStatus written = driver_.write(u);
    if (written != IoStatus::ok) {
      if (safety_.trip(FaultReason::actuator_write)) {
        fault_io_ = written;
        fault_errno_ = written == IoStatus::io_error ? driver_.last_error() : 0;
      }
      driver_.write(0.0);
    }
    const std::optional<double> applied = driver_.applied_voltage();
    record.sample.u_applied = applied.value_or(written == IoStatus::ok ? u : 0.0);
    loop_.record_applied(record.sample.u_applied, applied.has_value());

    if (const std::int64_t stall = stall_ns_.exchange(0); stall > 0) {
      const timespec until = to_timespec(now_ns() + stall);
      clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &until, nullptr);
    }
    const std::int64_t done = now_ns();
    record.compute_ns = done - woke;

    // Deadlines that have already passed are counted as missed, never run late.
    deadline = fast ? done + period_ns : deadline + period_ns;
    std::uint32_t missed = 0;
    while (deadline <= done) {
      deadline += period_ns;
      ++missed;
    }
    record.missed_deadlines = missed;
    safety_.add_missed_periods(missed);
    if (sim_ != nullptr && missed > 0) sim_->hold_for_periods(missed);
    consecutive_overruns_ = missed > 0 ? consecutive_overruns_ + 1 : 0;
    if (consecutive_overruns_ >= options_.max_consecutive_overruns ||
        missed >= static_cast<std::uint32_t>(options_.max_consecutive_overruns)) {
      safety_.trip(FaultReason::overrun);
      driver_.write(0.0);
    }

    record.commissioning = check_.result();
    record.applied_seq = applied_seq_;
    record.health = safety_.faulted() ? LoopHealth::fault : LoopHealth::running;
    record.fault = safety_.reason();
    record.io = fault_io_;
    record.io_errno = fault_errno_;
    record.plant_exit_status = driver_.exit_status();
    record.faults_entered = safety_.faults_entered();
    if (!ring_.push(record)) dropped_records_.fetch_add(1, std::memory_order_relaxed);
  }
  driver_.write(0.0);
}

}  // namespace selftune
