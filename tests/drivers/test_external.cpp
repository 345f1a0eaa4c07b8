// The external plant driver against real child processes (python3 -c, and the test plant
// tests/plants/ideal_motor.py): the protocol, every fault, the child's start and end.
#include <doctest/doctest.h>

#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <string>
#include <thread>
#include <vector>

#include "drivers/external/external_driver.hpp"

using namespace selftune;

namespace {

const std::string kIdealMotor = std::string(SELFTUNE_SOURCE_DIR) + "/tests/plants/ideal_motor.py";

/// A child that prints each of `lines` in turn, one per u it reads (the first before any u),
/// then exits when its stdin ends.
ExternalPlantConfig printing(const std::vector<std::string>& lines, double timeout_s = 5.0) {
  std::string list = "[";
  for (const auto& l : lines) list += "'" + l + "',";
  list += "]";
  const std::string program = "import sys\nfor l in " + list +
                              ":\n  sys.stdout.write(l + '\\n'); sys.stdout.flush()\n  "
                              "if not sys.stdin.readline(): break\n";
  return {{"python3", "-c", program}, timeout_s};
}

ExternalPlantConfig python(const std::string& program, double timeout_s = 5.0) {
  return {{"python3", "-c", program}, timeout_s};
}

double seconds_since(std::chrono::steady_clock::time_point start) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
}

bool process_gone(pid_t pid) { return kill(pid, 0) != 0 && errno == ESRCH; }

std::string configure_error(ExternalDriver& driver) {
  try {
    driver.configure();
  } catch (const DriverError& e) {
    return e.what();
  }
  FAIL("configure() accepted the child");
  return "";
}

}  // namespace

TEST_CASE("external plant: lock-step lines, SELFTUNE_TS in the environment, u sent as %.17g") {
  // y(0) is the sample time it was given; each next y is the u it got back, as text.
  ExternalDriver driver(python("import os, sys\nprint(os.environ['SELFTUNE_TS'], flush=True)\n"
                               "for line in sys.stdin:\n  print(line.strip(), flush=True)\n"),
                        0.025, ExternalTiming::lockstep);
  driver.configure();
  driver.activate();
  Reading r = driver.read();
  REQUIRE(r.status == IoStatus::ok);
  CHECK(r.value == 0.025);
  for (double u : {0.1, -1.0 / 3.0, 1e-300, 9.999999999999998, -0.0}) {
    REQUIRE(driver.write(u) == IoStatus::ok);
    CHECK(driver.write(42.0) == IoStatus::ok);  // a second write in the same sample is not sent
    r = driver.read();
    REQUIRE(r.status == IoStatus::ok);
    CHECK(r.value == u);  // %.17g round-trips exactly
  }
  const pid_t pid = driver.pid();
  driver.deactivate();
  CHECK(process_gone(pid));
  CHECK(driver.exit_description() == "exited with status 0");
}

TEST_CASE("external plant: what a line may be") {
  // Blanks and a CRLF around a number are fine, and a leading +.
  ExternalDriver good(printing({" 1.5\\r", "+2", "-1e-3\\t", "0"}), 0.05, ExternalTiming::lockstep);
  good.configure();
  good.activate();
  for (double expected : {1.5, 2.0, -1e-3, 0.0}) {
    const Reading r = good.read();
    REQUIRE(r.status == IoStatus::ok);
    CHECK(r.value == expected);
    good.write(0.0);
  }
  // Not a number (EBADMSG), not finite (not_finite), too long (EMSGSIZE): each is one fault,
  // and the next line is read normally.
  struct Bad {
    std::string line;
    IoStatus status;
    int error;
  };
  const std::vector<Bad> bad = {{"abc", IoStatus::io_error, EBADMSG},    {"1.5x", IoStatus::io_error, EBADMSG},
                                {"", IoStatus::io_error, EBADMSG},       {"1 2", IoStatus::io_error, EBADMSG},
                                {"0x10", IoStatus::io_error, EBADMSG},   {"nan", IoStatus::not_finite, 0},
                                {"-inf", IoStatus::not_finite, 0},       {"1e999", IoStatus::not_finite, 0},
                                {std::string(200, '1'), IoStatus::io_error, EMSGSIZE},
                                // Found by an adversarial session: an underflow was "not a finite
                                // number", and a NUL byte cut the quoted line short.
                                {"1e-400", IoStatus::io_error, ERANGE},  {"1\\x005", IoStatus::io_error, EBADMSG}};
  std::vector<std::string> lines = {"0"};
  for (const auto& b : bad) {
    lines.push_back(b.line);
    lines.push_back("7");
  }
  ExternalDriver driver(printing(lines), 0.05, ExternalTiming::lockstep);
  driver.configure();
  driver.activate();
  CHECK(driver.read().value == 0.0);
  for (const auto& b : bad) {
    INFO("line \"" << b.line.substr(0, 20) << "\"");
    REQUIRE(driver.write(0.0) == IoStatus::ok);
    const Reading r = driver.read();
    CHECK(r.status == b.status);
    if (b.error != 0) CHECK(driver.last_error() == b.error);
    MESSAGE("\"" << b.line.substr(0, 20) << "\": " << std::string(driver.last_fault()));
    if (b.error == ERANGE) CHECK(std::string(driver.last_fault()).find("too small for a double") != std::string::npos);
    if (b.line == "1\\x005") CHECK(std::string(driver.last_fault()).find("printed \"1\\x005\": not a number") != std::string::npos);
    REQUIRE(driver.write(0.0) == IoStatus::ok);
    const Reading next = driver.read();
    REQUIRE(next.status == IoStatus::ok);
    CHECK(next.value == 7.0);
  }
}

TEST_CASE("external plant: a child that exits early is EPIPE on read, and its status is known") {
  ExternalDriver driver({{"python3", kIdealMotor, "--fault", "exit", "--after", "3"}, 5.0}, 0.05,
                        ExternalTiming::lockstep);
  driver.configure();
  driver.activate();
  for (int n = 0; n < 3; ++n) {
    REQUIRE(driver.read().status == IoStatus::ok);
    REQUIRE(driver.write(1.0) == IoStatus::ok);
  }
  const Reading r = driver.read();
  CHECK(r.status == IoStatus::io_error);
  CHECK(driver.last_error() == EPIPE);
  CHECK(std::string(driver.last_fault()).find("closed its stdout") != std::string::npos);
  CHECK(driver.write(0.0) == IoStatus::ok);  // no sample was read: nothing is owed
  driver.deactivate();
  CHECK(driver.exit_description() == "exited with status 3");
}

TEST_CASE("external plant: a child that stops reading its stdin, or closes it, fails the write, never blocks or kills us") {
  // SIGPIPE keeps its default action in this test program: a write to a closed pipe must not end it.
  struct sigaction pipe_action{};
  sigaction(SIGPIPE, nullptr, &pipe_action);
  const bool default_action = pipe_action.sa_handler == SIG_DFL;
  REQUIRE(default_action);
  {
    ExternalDriver driver(python("import os, sys\nos.close(0)\nwhile True:\n  print(0, flush=True)\n"), 0.05,
                          ExternalTiming::lockstep);
    driver.configure();
    driver.activate();
    std::this_thread::sleep_for(std::chrono::milliseconds(200));  // it has closed its stdin by now
    REQUIRE(driver.read().status == IoStatus::ok);
    CHECK(driver.write(1.0) == IoStatus::io_error);
    CHECK(driver.last_error() == EPIPE);
    MESSAGE("closed stdin: " << std::string(driver.last_fault()));
  }
  {
    // It prints without reading: the pipe to it fills (64 KiB) and a write gives up after the
    // timeout instead of blocking the caller.
    ExternalDriver driver(python("while True:\n  print(0, flush=True)\n", 3.0), 0.05,
                          ExternalTiming::lockstep);
    driver.configure();
    driver.activate();
    IoStatus written = IoStatus::ok;
    int n = 0;
    for (; n < 100000 && written == IoStatus::ok; ++n) {
      REQUIRE(driver.read().status == IoStatus::ok);
      written = driver.write(1.0);
    }
    CHECK(written == IoStatus::io_error);
    CHECK(driver.last_error() == EAGAIN);
    MESSAGE("a child that does not read: the write failed after " << n << " samples: " << std::string(driver.last_fault()));
  }
}

TEST_CASE("external plant: start-up refusals say what happened") {
  SUBCASE("command not found") {
    ExternalDriver driver({{"selftune-no-such-plant-program", "x"}, 5.0}, 0.05, ExternalTiming::lockstep);
    const std::string error = configure_error(driver);
    MESSAGE(error);
    CHECK(error.find("plant.external.command[0]: cannot run \"selftune-no-such-plant-program\"") != std::string::npos);
    CHECK(error.find("No such file or directory") != std::string::npos);
    CHECK(error.find("PATH") != std::string::npos);
  }
  SUBCASE("not executable") {
    ExternalDriver driver({{kIdealMotor + "/nope"}, 5.0}, 0.05, ExternalTiming::lockstep);
    CHECK(configure_error(driver).find("cannot run") != std::string::npos);
  }
  SUBCASE("exits before y(0)") {
    ExternalDriver driver({{"python3", kIdealMotor, "--fault", "exit", "--after", "0"}, 5.0}, 0.05,
                          ExternalTiming::lockstep);
    const std::string error = configure_error(driver);
    MESSAGE(error);
    CHECK(error.find("exited before printing its first measurement y(0) (exited with status 3)") != std::string::npos);
  }
  SUBCASE("never prints") {
    ExternalDriver driver({{"python3", kIdealMotor, "--fault", "silent", "--after", "0"}, 0.5}, 0.05,
                          ExternalTiming::lockstep);
    const auto start = std::chrono::steady_clock::now();
    const std::string error = configure_error(driver);
    MESSAGE(error);
    CHECK(error.find("printed no first measurement y(0) within plant.external.timeout = 0.5 s") != std::string::npos);
    CHECK(seconds_since(start) < 3.0);  // 0.5 s, then stdin closed: it exits at once
  }
  SUBCASE("prints garbage first") {
    ExternalDriver driver({{"python3", kIdealMotor, "--fault", "garbage", "--after", "0"}, 5.0}, 0.05,
                          ExternalTiming::lockstep);
    const std::string error = configure_error(driver);
    MESSAGE(error);
    CHECK(error.find("printed \"hello\" as its first measurement y(0): not a number") != std::string::npos);
  }
  SUBCASE("invalid settings") {
    ExternalDriver driver({{}, 5.0}, 0.05, ExternalTiming::lockstep);
    CHECK(configure_error(driver).find("plant.external.command must be a non-empty array") != std::string::npos);
  }
}

TEST_CASE("external plant: a child that ignores the end of its stdin is killed after 1 s and reaped") {
  ExternalDriver driver({{"python3", kIdealMotor, "--fault", "ignore-eof", "--after", "0"}, 5.0}, 0.05,
                        ExternalTiming::lockstep);
  driver.configure();
  driver.activate();
  REQUIRE(driver.read().status == IoStatus::ok);
  REQUIRE(driver.write(0.5) == IoStatus::ok);
  REQUIRE(driver.read().status == IoStatus::ok);
  const pid_t pid = driver.pid();
  REQUIRE(pid > 0);
  const auto start = std::chrono::steady_clock::now();
  driver.deactivate();
  const double took = seconds_since(start);
  MESSAGE("deactivate() with a child that ignores EOF took " << took << " s: " << driver.exit_description());
  CHECK(took >= 1.0);
  CHECK(took < 1.5);
  CHECK(driver.exit_description() == "was killed by signal 9 (SIGKILL)");
  CHECK(process_gone(pid));  // reaped: not even a zombie
  CHECK(waitpid(pid, nullptr, WNOHANG) == -1);
  driver.deactivate();  // twice is harmless
}

TEST_CASE("external plant: a well-behaved child ends at once when its stdin closes") {
  ExternalDriver driver({{"python3", kIdealMotor}, 5.0}, 0.05, ExternalTiming::lockstep);
  driver.configure();
  driver.activate();
  REQUIRE(driver.read().status == IoStatus::ok);
  REQUIRE(driver.write(2.0) == IoStatus::ok);
  REQUIRE(driver.read().status == IoStatus::ok);
  const auto start = std::chrono::steady_clock::now();
  driver.deactivate();
  CHECK(seconds_since(start) < 1.0);
  CHECK(driver.exit_description() == "exited with status 0");  // it was not killed
}

TEST_CASE("external plant: real time: a late answer is ETIME within the period, and the loop catches up") {
  const double period = 0.02;
  // Answers at once, except that after 5 samples it sleeps 0.1 s (five periods) once.
  ExternalDriver driver({{"python3", kIdealMotor, "--fault", "sleep:0.1", "--after", "5"}, 5.0}, period,
                        ExternalTiming::realtime);
  driver.configure();
  driver.activate();
  int timeouts = 0, on_time_after_stall = 0;
  double shortest_timeout = 1.0, longest_wait = 0.0;
  for (int n = 0; n < 40; ++n) {
    const auto start = std::chrono::steady_clock::now();
    const Reading r = driver.read();
    const double waited = seconds_since(start);
    longest_wait = std::max(longest_wait, waited);
    if (r.status != IoStatus::ok) {
      CHECK(driver.last_error() == ETIME);
      ++timeouts;
      shortest_timeout = std::min(shortest_timeout, waited);
    } else {
      CHECK(std::isfinite(r.value));
      if (n >= 20) ++on_time_after_stall;
    }
    REQUIRE(driver.write(1.0) == IoStatus::ok);
    std::this_thread::sleep_for(std::chrono::duration<double>(period - std::min(period, seconds_since(start))));
  }
  MESSAGE("a 0.1 s stall at a 0.02 s period: " << timeouts << " late samples, reads gave up after "
                                               << shortest_timeout << " s at the least, longest read " << longest_wait
                                               << " s, " << on_time_after_stall << " of the last 20 on time");
  CHECK(timeouts >= 1);
  CHECK(shortest_timeout >= 0.9 * period - 1e-4);  // ppoll does not give up early ...
  CHECK(longest_wait < 0.08);                      // ... nor wait out the 0.1 s stall, whatever the scheduling
  // Caught up: the newest line is taken, so the reads are on time again (but on a loaded machine).
  CHECK(on_time_after_stall >= 15);
}

TEST_CASE("external plant: the child gets a clean start: no inherited descriptors, no blocked signals") {
  // Deliberately without O_CLOEXEC, and high enough not to be the child's own listdir descriptor.
  const int null_fd = open("/dev/null", O_RDONLY | O_CLOEXEC);
  const int leaked = fcntl(null_fd, F_DUPFD, 100);
  close(null_fd);
  REQUIRE(leaked >= 100);
  sigset_t block, previous;
  sigemptyset(&block);
  sigaddset(&block, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &block, &previous);
  ExternalDriver driver(python("import os, signal\nopen_fds = sorted(int(f) for f in os.listdir('/proc/self/fd'))\n"
                               "blocked = len(signal.pthread_sigmask(signal.SIG_BLOCK, []))\n"
                               "own_group = os.getpgid(0) == os.getpid()\n"
                               "print(1000 * blocked + 10 * (" + std::to_string(leaked) + " in open_fds) + own_group, flush=True)\n"
                               "import sys\nsys.stdin.read()\n"),
                        0.05, ExternalTiming::lockstep);
  driver.configure();
  pthread_sigmask(SIG_SETMASK, &previous, nullptr);
  close(leaked);
  driver.activate();
  const Reading r = driver.read();
  REQUIRE(r.status == IoStatus::ok);
  CHECK(r.value == 1.0);  // no signal blocked, our descriptor not inherited, its own process group
}

TEST_CASE("external plant settings: validation names the field") {
  CHECK(ExternalPlantConfig{{"python3"}, 10.0}.validate() == std::nullopt);
  CHECK(ExternalPlantConfig{{}, 10.0}.validate()->field == "plant.external.command");
  CHECK(ExternalPlantConfig{{"python3", ""}, 10.0}.validate()->field == "plant.external.command[1]");
  CHECK(ExternalPlantConfig{{std::string("py\0thon", 7)}, 10.0}.validate()->field == "plant.external.command[0]");
  CHECK(ExternalPlantConfig{{"python3"}, 0.0}.validate()->field == "plant.external.timeout");
  CHECK(ExternalPlantConfig{{"python3"}, NAN}.validate()->field == "plant.external.timeout");
  CHECK(ExternalPlantConfig{{"python3"}, 1e9}.validate()->field == "plant.external.timeout");
}
