// Proves that ExternalDriver::read() and write() allocate nothing, on their good and their
// fault paths (a line that is not a number, NaN, a line too long, a late answer), against a
// real child process: a counting global operator new, as for the loop and the Comedi driver.
#include <doctest/doctest.h>

#include <cerrno>
#include <string>

#include "drivers/external/external_driver.hpp"

#include "tests/allocation_counter.hpp"

using namespace selftune;
using selftune::testing::CountAllocations;

TEST_CASE("ExternalDriver read() and write() allocate nothing, failing or not") {
  // A plant y(n+1) = 0.9 y(n) + 0.1 u(n) that misbehaves on some samples.
  const std::string program =
      "import sys, time\n"
      "y, n = 0.0, 0\n"
      "print(y, flush=True)\n"
      "for line in sys.stdin:\n"
      "  n += 1\n"
      "  y = 0.9 * y + 0.1 * float(line)\n"
      "  if n == 100: print('hello', flush=True)\n"
      "  elif n == 200: print('nan', flush=True)\n"
      "  elif n == 300: print('1' * 300, flush=True)\n"
      "  elif n == 400: time.sleep(0.05); print(y, flush=True)\n"
      "  else: print(y, flush=True)\n";
  ExternalDriver driver({{"python3", "-c", program}, 5.0}, 0.01, ExternalTiming::realtime);
  driver.configure();  // allocates: not real-time
  driver.activate();
  int failed = 0, late = 0;
  long allocations = 0;
  {
    CountAllocations scope;
    for (int n = 0; n < 600; ++n) {
      const Reading r = driver.read();
      if (r.status != IoStatus::ok) ++failed;
      if (r.status != IoStatus::ok && driver.last_error() == ETIME) ++late;
      if (driver.write(r.status == IoStatus::ok ? 1.0 - r.value : 0.0) != IoStatus::ok) ++failed;
    }
    allocations = scope.count();
  }
  driver.deactivate();
  CHECK(allocations == 0);
  CHECK(failed >= 4);  // the three bad lines and at least one late answer
  CHECK(late >= 1);
}
