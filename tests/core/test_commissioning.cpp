// The commissioning check against the simulated motor, healthy and miswired.
#include <doctest/doctest.h>

#include <cmath>
#include <functional>

#include "core/commissioning.hpp"
#include "drivers/sim/sim_motor.hpp"

using namespace selftune;

namespace {

struct Rig {
  /// What the plant sees of the command (a disconnected amplifier: nothing).
  std::function<double(double)> actuator = [](double u) { return u; };
  /// What the sensor reports of the plant's reading (a reversed or dead sensor).
  std::function<double(double)> sensor = [](double y) { return y; };
  double noise = 0.001;
  double Ts = 0.01;
  int expected_sign = 1;
  double voltage_limit = 10.0;
  CommissioningConfig config;
};

struct Outcome {
  CommissioningResult result;
  double max_abs_u = 0;
  double samples = 0;
  double final_angle = 0;
};

Outcome run(const Rig& rig, int max_samples = 100000) {
  SimPlantSettings plant;
  plant.noise_std = rig.noise;
  SimMotor motor(plant, rig.Ts);
  CommissioningCheck check;
  check.start(rig.config, rig.Ts, rig.voltage_limit, rig.expected_sign);
  Outcome out;
  for (int n = 0; n < max_samples && check.running(); ++n) {
    const double u = check.step(rig.sensor(motor.read()));
    out.max_abs_u = std::max(out.max_abs_u, std::abs(u));
    motor.write(rig.actuator(u));
    ++out.samples;
  }
  out.result = check.result();
  out.final_angle = motor.angle();
  return out;
}

}  // namespace

TEST_CASE("commissioning passes on a healthy motor, moving a little each way at a small voltage") {
  for (double Ts : {0.001, 0.01, 0.05}) {
    Rig rig;
    rig.Ts = Ts;
    const Outcome o = run(rig);
    CAPTURE(Ts);
    CHECK(o.result.verdict == CommissioningVerdict::passed);
    CHECK(o.result.moved_pos_rad > 0.02);
    CHECK(o.result.moved_neg_rad < -0.02);
    // The paper motor moves at about 9 rad/s per volt: a fraction of a volt is enough.
    CHECK(o.result.breakaway_pos_v > 0.0);
    CHECK(o.result.breakaway_pos_v < 0.5);
    CHECK(o.result.breakaway_neg_v < 0.0);
    CHECK(o.result.breakaway_neg_v > -0.5);
    CHECK(std::abs(o.result.moved_pos_rad) < 0.5);  // small, as a check must be
    CHECK(o.result.noise_rad == doctest::Approx(0.001).epsilon(0.3));
    CHECK(o.result.duration_s < 1.0 + 2 * (3.25 + 0.5) + 0.1);
    MESSAGE("Ts " << Ts << ": breakaway +" << o.result.breakaway_pos_v << " / " << o.result.breakaway_neg_v
                  << " V, moved " << o.result.moved_pos_rad << " / " << o.result.moved_neg_rad << " rad, noise "
                  << o.result.noise_rad << " rad, " << o.result.duration_s << " s");
  }
}

TEST_CASE("commissioning measures the break-away voltage of a dead zone") {
  Rig rig;
  // 0.5 V of dead zone (static friction seen from the amplifier's input).
  rig.actuator = [](double u) { return std::copysign(std::max(std::abs(u) - 0.5, 0.0), u); };
  const Outcome o = run(rig);
  CHECK(o.result.verdict == CommissioningVerdict::passed);
  CHECK(o.result.breakaway_pos_v > 0.5);
  CHECK(o.result.breakaway_pos_v < 0.8);
  CHECK(o.result.breakaway_neg_v < -0.5);
  CHECK(o.result.breakaway_neg_v > -0.8);
}

TEST_CASE("commissioning fails a reversed sensor, and accepts it when the gain sign says so") {
  Rig rig;
  rig.sensor = [](double y) { return -y; };
  Outcome o = run(rig);
  CHECK(o.result.verdict == CommissioningVerdict::reversed);
  CHECK(o.result.moved_pos_rad < 0);
  rig.expected_sign = -1;
  o = run(rig);
  CHECK(o.result.verdict == CommissioningVerdict::passed);
}

TEST_CASE("commissioning fails a dead sensor and a disconnected amplifier, at no more than max_v") {
  Rig dead;
  dead.sensor = [](double) { return 0.123; };
  Outcome o = run(dead);
  CHECK(o.result.verdict == CommissioningVerdict::dead_sensor);
  CHECK(o.max_abs_u <= 3.0);
  CHECK(o.max_abs_u > 2.9);  // it did try, up to max_v

  Rig disconnected;
  disconnected.actuator = [](double) { return 0.0; };
  o = run(disconnected);
  CHECK(o.result.verdict == CommissioningVerdict::no_motion);
  CHECK(std::isnan(o.result.breakaway_pos_v));
  CHECK(std::isnan(o.result.breakaway_neg_v));

  // The loop's voltage limit caps the pushes below max_v.
  disconnected.voltage_limit = 1.5;
  o = run(disconnected);
  CHECK(o.max_abs_u <= 1.5);
  CHECK(o.result.verdict == CommissioningVerdict::no_motion);
}

TEST_CASE("commissioning fails an end stop, a sensor gain far too large and a noisy reading") {
  Rig stop;
  stop.actuator = [](double u) { return std::min(u, 0.0); };  // at its upper stop: only down moves it
  CHECK(run(stop).result.verdict == CommissioningVerdict::one_way);

  Rig huge;
  huge.sensor = [](double y) { return 2000.0 * y; };  // rad where it should be mrad
  huge.noise = 1e-7;
  const Outcome o = run(huge);
  CHECK(o.result.verdict == CommissioningVerdict::implausible);

  Rig noisy;
  noisy.noise = 0.2;
  const Outcome n = run(noisy);
  CHECK(n.result.verdict == CommissioningVerdict::noisy);
  CHECK(n.max_abs_u == 0.0);  // nothing is pushed on a reading like that
}

TEST_CASE("an aborted check stops pushing at once") {
  SimPlantSettings plant;
  SimMotor motor(plant, 0.01);
  CommissioningCheck check;
  check.start(CommissioningConfig{}, 0.01, 10.0, 1);
  double u = 0;
  for (int n = 0; n < 120; ++n) u = check.step(motor.read());  // into the first push
  CHECK(check.running());
  CHECK(u > 0.0);
  check.abort();
  CHECK_FALSE(check.running());
  CHECK(check.result().verdict == CommissioningVerdict::aborted);
  CHECK(check.step(motor.read()) == 0.0);
}

TEST_CASE("commissioning settings are validated by name") {
  CommissioningConfig c;
  CHECK_FALSE(c.validate());
  c.max_v = 0;
  CHECK(c.validate()->field == "commission.max_v");
  c = CommissioningConfig{};
  c.max_move_rad = c.move_rad;
  CHECK(c.validate()->field == "commission.max_move_rad");
  c = CommissioningConfig{};
  c.ramp_v_per_s = NAN;
  CHECK(c.validate()->field == "commission.ramp_v_per_s");
}
