// Proves that ComediDriver::read() and write() allocate nothing, on their good and their fault
// paths, against the fake board (whose calls allocate nothing either): a counting global
// operator new, as tests/core/test_no_malloc.cpp does for the loop.
#include <doctest/doctest.h>

#include <stdlib.h>

#include <atomic>
#include <cerrno>
#include <cstdlib>
#include <filesystem>
#include <new>
#include <string>

#include "drivers/comedi/comedi_driver.hpp"
#include "tests/drivers/fake_comedi.hpp"

#include "tests/allocation_counter.hpp"

using namespace selftune;
using selftune::testing::CountAllocations;
using selftune::testing::g_allocations;

TEST_CASE("ComediDriver read() and write() allocate nothing, failing or not") {
  fake_comedi::reset();
  char pattern[] = "/tmp/selftune-comedi-no-malloc-XXXXXX";
  REQUIRE(mkdtemp(pattern) != nullptr);
  const std::string calibration = std::string(pattern) + "/cal";
  fake_comedi::write_calibration_file(calibration);
  fake_comedi::board().calibration_path = calibration;

  ComediConfig config;
  config.sensor_gain = 1.0 / 3.0;
  config.actuator_gain = 2.5;
  ComediDriver driver(config);
  driver.configure();  // allocates: not real-time
  driver.activate();
  // Faults switched on part-way, set up before counting: 200 good reads, then ETIME for 50;
  // writes fail with EACCES for 50 calls in the middle.
  fake_comedi::Board& b = fake_comedi::board();
  b.read_error = ETIME;
  b.read_error_after = fake_comedi::read_count() + 200;
  b.read_error_count = 50;
  b.write_error = EACCES;
  b.write_error_after = fake_comedi::write_count() + 300;
  b.write_error_count = 50;

  long failed_reads = 0;
  long failed_writes = 0;
  int errors = 0;
  long allocations = 0;
  {
    CountAllocations scope;
    double y_prev = 0.0;
    for (int n = 0; n < 1000; ++n) {
      const Reading r = driver.read();
      if (r.status != IoStatus::ok) ++failed_reads;
      const double y = r.status == IoStatus::ok ? r.value : y_prev;
      const IoStatus w = driver.write(0.5 * (1.0 - y) - 0.05 * (y - y_prev) / 0.05);
      if (w != IoStatus::ok) ++failed_writes;
      errors += driver.last_errno() != 0 ? 1 : 0;
      y_prev = y;
    }
    driver.deactivate();
    allocations = g_allocations.load();
  }
  CHECK(allocations == 0);
  CHECK(failed_reads == 50);
  CHECK(failed_writes > 0);  // each failed command is followed by a failed zero: about 25
  CHECK(errors > 0);
  std::filesystem::remove_all(pattern);
}
