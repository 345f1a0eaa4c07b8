#include <doctest/doctest.h>

#include <cmath>

#include "core/pd.hpp"

using namespace selftune;

TEST_CASE("PD step response equals the closed form of eq 14: Kp + Kd alpha^n") {
  const PdConfig config{0.5, 2.5, 0.1};
  DigitalPd pd(config);
  double e_prev = 0.0;
  for (int n = 0; n < 20; ++n) {
    const double u = pd.step(1.0, e_prev);
    e_prev = 1.0;
    CHECK(u == doctest::Approx(config.kp + config.kd * std::pow(config.alpha, n)).epsilon(1e-14));
  }
}

TEST_CASE("PD ramp response: Kp n + Kd (1 - alpha^(n+1)) / (1 - alpha)") {
  const PdConfig config{1.3, 0.7, 0.6};
  DigitalPd pd(config);
  double e_prev = 0.0;
  for (int n = 0; n < 30; ++n) {
    const double e = n;
    const double u = pd.step(e, e_prev);
    e_prev = e;
    // The derivative of a ramp that starts at e(0) = 0 is a step from n = 1.
    const double derivative = n == 0 ? 0.0 : config.kd * (1.0 - std::pow(config.alpha, n)) / (1.0 - config.alpha);
    CHECK(u == doctest::Approx(config.kp * n + derivative).epsilon(1e-12));
  }
}

TEST_CASE("PD tracking makes the hand-over bumpless") {
  DigitalPd pd(PdConfig{0.5, 2.5, 0.1});
  pd.track(4.0, 0.2);  // the other controller applied 4 V at error 0.2
  // With the same error again, the output continues from 4 V decayed by alpha in the D part.
  const double u = pd.step(0.2, 0.2);
  CHECK(u == doctest::Approx(0.5 * 0.2 + 0.1 * (4.0 - 0.5 * 0.2)));
}

TEST_CASE("PD validation") {
  PdConfig c;
  c.alpha = 1.0;
  CHECK(c.validate()->field == "pd.alpha");
  c.alpha = -0.1;
  CHECK(c.validate()->field == "pd.alpha");
  c = PdConfig{};
  c.kp = INFINITY;
  CHECK(c.validate()->field == "pd.kp");
  c = PdConfig{};
  c.kd = 1e9;
  CHECK(c.validate()->field == "pd.kd");
  CHECK_FALSE(PdConfig{}.validate());
}
