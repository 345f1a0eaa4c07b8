// The simulator's rig nonlinearities (friction, dead zone, backlash, sensor bias and dead band)
// against closed forms, a second method or an independent implementation in the test.

#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <numbers>
#include <vector>

#include "drivers/sim/sim_motor.hpp"

using namespace selftune;

namespace {

constexpr double kPi = std::numbers::pi;

/// A deterministic, PRBS-like test input: switches between levels every few samples.
double test_input(int n) {
  static constexpr double levels[] = {1.5, -0.8, 0.4, -1.6, 2.0, -0.3, 0.9, -1.1};
  return levels[(n * 7 / 5) % 8];
}

/// Voltage at which a motor at rest breaks away: the stall torque Km u / Ra equals static friction.
double breakaway_voltage(const SimPlantSettings& p) {
  return p.dead_zone + p.friction.static_torque * p.motor.Ra / p.motor.Km;
}

SimPlantSettings with_friction(double coulomb, double static_torque, double stribeck_speed = 0.1) {
  SimPlantSettings p;
  p.friction.coulomb = coulomb;
  p.friction.static_torque = static_torque;
  p.friction.stribeck_speed = stribeck_speed;
  return p;
}

}  // namespace

TEST_CASE("substeps of the exact ZOH compose to the exact ZOH of the sample: the linear part stays exact") {
  SimPlantSettings stepped;
  stepped.backlash = 1e-300;  // turns the substep integration on and changes nothing else
  SimMotor a(SimPlantSettings{}, 0.05), b(stepped, 0.05);
  REQUIRE(b.substeps() == 500);
  for (int n = 0; n < 400; ++n) {
    a.write(test_input(n));
    b.write(test_input(n));
    REQUIRE(b.angle() == doctest::Approx(a.angle()).epsilon(1e-11).scale(1.0));
    REQUIRE(b.speed() == doctest::Approx(a.speed()).epsilon(1e-11).scale(1.0));
  }
}

TEST_CASE("static friction: below the break-away voltage the rotor never moves, just above it does") {
  SimPlantSettings p = with_friction(0.023, 0.030);
  p.dead_zone = 0.1;
  const double breakaway = breakaway_voltage(p);  // 0.1 + 0.03 * 1.35 / 0.1 = 0.505 V
  CHECK(breakaway == doctest::Approx(0.505));
  for (const double sign : {1.0, -1.0}) {
    SimMotor held(p, 0.01);
    for (int n = 0; n < 300; ++n) held.write(sign * 0.98 * breakaway);
    CHECK(held.angle() == 0.0);
    CHECK(held.speed() == 0.0);
    CHECK(held.stuck());
    SimMotor moving(p, 0.01);
    for (int n = 0; n < 300; ++n) moving.write(sign * 1.02 * breakaway);
    CHECK(sign * moving.angle() > 0.01);
    CHECK(!moving.stuck());
  }
}

TEST_CASE("Coulomb friction at speed: the steady speed is (Km u / Ra - Fc) / (Bm + Km Kb / Ra)") {
  const SimPlantSettings p = with_friction(0.02, 0.02);
  const MotorParams& m = p.motor;
  for (const double u : {1.0, -2.5, 6.0}) {
    SimMotor sim(p, 0.01);
    for (int n = 0; n < 800; ++n) sim.write(u);
    const double expected = std::copysign(m.Km * std::abs(u) / m.Ra - 0.02, u) / (m.Bm + m.Km * m.Kb / m.Ra);
    CHECK(sim.speed() == doctest::Approx(expected).epsilon(1e-9));
  }
}

TEST_CASE("the Stribeck curve: the steady speed solves Km (u - Kb w) / Ra = Bm w + F(w), found by bisection") {
  // A Stribeck speed wide enough that, at the equilibrium, friction falls with speed more slowly
  // than the back-EMF damps: it is stable and the simulation must settle on it.
  const SimPlantSettings p = with_friction(0.02, 0.03, 1.0);
  const MotorParams& m = p.motor;
  const auto excess_torque = [&](double w) {
    const double friction = 0.02 + 0.01 * std::exp(-(w / 1.0) * (w / 1.0));
    return m.Km * (0.45 - m.Kb * w) / m.Ra - m.Bm * w - friction;
  };
  double lo = 1e-9, hi = 100.0;
  REQUIRE(excess_torque(lo) > 0.0);
  for (int i = 0; i < 200; ++i) (excess_torque(0.5 * (lo + hi)) > 0.0 ? lo : hi) = 0.5 * (lo + hi);
  SimMotor sim(p, 0.01);
  for (int n = 0; n < 1500; ++n) sim.write(0.45);
  MESSAGE("steady speed on the Stribeck curve at 0.45 V: " << sim.speed() << " rad/s, bisection " << lo);
  CHECK(lo > 0.2);  // on the curve's slope, not at its Coulomb tail
  CHECK(sim.speed() == doctest::Approx(lo).epsilon(1e-7));
}

TEST_CASE("coasting to rest: stops when and where the closed form says, then stays exactly at rest") {
  // With u = 0 and the electrical pole neglected (La / Ra = 0.4 ms against Jm / beta = 0.23 s):
  // Jm dw/dt = -beta w - Fc, beta = Bm + Km Kb / Ra, so w stops at t* = Jm / beta ln(1 + beta w0 / Fc)
  // after turning (Jm / beta)(w0 + Fc / beta)(1 - exp(-beta t* / Jm)) - Fc t* / beta.
  const double Fc = 0.02;
  const SimPlantSettings p = with_friction(Fc, Fc);
  const MotorParams& m = p.motor;
  const double beta = m.Bm + m.Km * m.Kb / m.Ra;
  const double Ts = 0.001;
  SimMotor sim(p, Ts);
  for (int n = 0; n < 1000; ++n) sim.write(3.0);
  const double w0 = sim.speed(), angle0 = sim.angle();
  const double t_stop = m.Jm / beta * std::log(1.0 + beta * w0 / Fc);
  const double travel = m.Jm / beta * (w0 + Fc / beta) * (1.0 - std::exp(-beta * t_stop / m.Jm)) - Fc * t_stop / beta;
  double stopped_at = -1.0;
  int sign_changes = 0;
  double previous_speed = w0;
  for (int n = 1; n <= 2000; ++n) {
    sim.write(0.0);
    if (sim.speed() * previous_speed < 0.0) ++sign_changes;
    if (sim.speed() != 0.0) previous_speed = sim.speed();
    if (sim.speed() == 0.0 && stopped_at < 0.0) stopped_at = n * Ts;
  }
  MESSAGE("coasting from " << w0 << " rad/s: stopped at " << stopped_at << " s (closed form " << t_stop
                           << " s) after " << sim.angle() - angle0 << " rad (closed form " << travel << ")");
  CHECK(stopped_at == doctest::Approx(t_stop).epsilon(0.01));
  CHECK(sim.angle() - angle0 == doctest::Approx(travel).epsilon(0.005));
  CHECK(sign_changes == 0);
  const double rest_angle = sim.angle();
  for (int n = 0; n < 500; ++n) sim.write(0.0);
  CHECK(sim.speed() == 0.0);
  CHECK(sim.angle() == rest_angle);
}

TEST_CASE("reversing against friction: the rotor passes through zero speed once and without chatter") {
  SimPlantSettings p = with_friction(0.023, 0.030);
  SimMotor sim(p, 0.05);
  for (int n = 0; n < 20; ++n) sim.write(2.0);
  REQUIRE(sim.speed() > 1.0);
  int sign_changes = 0, zero_samples = 0;
  double previous = sim.speed();
  for (int n = 0; n < 40; ++n) {
    sim.write(-2.0);
    if (sim.speed() == 0.0) ++zero_samples;
    if (sim.speed() * previous < 0.0) ++sign_changes;
    if (sim.speed() != 0.0) previous = sim.speed();
  }
  CHECK(sign_changes == 1);
  CHECK(zero_samples == 0);  // -2 V is far beyond break-away: it does not stick on the way through
  CHECK(sim.speed() < -1.0);
}

TEST_CASE("the amplifier dead zone is the motor driven by sign(u) max(|u| - d, 0)") {
  SimPlantSettings p;
  p.dead_zone = 0.3;
  SimMotor with_zone(p, 0.05), reference(SimPlantSettings{}, 0.05);
  for (int n = 0; n < 300; ++n) {
    const double u = test_input(n) * ((n % 13 < 4) ? 0.15 : 1.0);  // some of it inside the zone
    with_zone.write(u);
    reference.write(std::abs(u) <= 0.3 ? 0.0 : u - std::copysign(0.3, u));
    REQUIRE(with_zone.angle() == doctest::Approx(reference.angle()).epsilon(1e-14).scale(1.0));
  }
  SimMotor quiet(p, 0.05);
  for (int n = 0; n < 100; ++n) quiet.write(n % 2 ? 0.3 : -0.29);
  CHECK(quiet.angle() == 0.0);
}

TEST_CASE("backlash: the output is the play operator of the motor angle, computed here substep by substep") {
  const double Ts = 0.05, play = 0.03;
  SimPlantSettings p;
  p.backlash = play;
  SimMotor sim(p, Ts);
  const int substeps = sim.substeps();
  // The same linear motor sampled at the substep: its angle at every substep drives the operator.
  SimMotor fine(SimPlantSettings{}, Ts / substeps);
  double output = 0.0;
  double lowest_lag = 0.0, highest_lag = 0.0;
  for (int n = 0; n < 300; ++n) {
    const double u = 0.6 * std::sin(2.0 * kPi * n * Ts / 3.0);  // back and forth, reversing every 1.5 s
    sim.write(u);
    for (int k = 0; k < substeps; ++k) {
      fine.write(u);
      output = std::clamp(output, fine.angle() - 0.5 * play, fine.angle() + 0.5 * play);
    }
    REQUIRE(sim.angle() == doctest::Approx(fine.angle()).epsilon(1e-10).scale(1.0));
    REQUIRE(sim.output_angle() == doctest::Approx(output).epsilon(1e-10).scale(1.0));
    lowest_lag = std::min(lowest_lag, sim.output_angle() - sim.angle());
    highest_lag = std::max(highest_lag, sim.output_angle() - sim.angle());
  }
  // Both flanks of the play were taken up, and the output never left it.
  CHECK(lowest_lag == doctest::Approx(-0.5 * play));
  CHECK(highest_lag == doctest::Approx(0.5 * play));
}

TEST_CASE("the sensor: bias, a one-turn potentiometer's wrap and the dead band where it reads its track's end") {
  SimPlantSettings p;
  p.sensor_bias = 0.01;
  p.initial_angle = 0.5;
  CHECK(SimMotor(p, 0.05).read() == doctest::Approx(0.51).epsilon(1e-15));

  p = SimPlantSettings{};
  p.sensor_dead_band = 10.0 * kPi / 180.0;
  const double track_end = kPi - 5.0 * kPi / 180.0;
  const struct {
    double angle, reading;
  } cases[] = {{0.5, 0.5},
               {4.0, 4.0 - 2.0 * kPi},       // a turn further: the same place on the track
               {-7.0, -7.0 + 2.0 * kPi},
               {kPi - 0.01, track_end},      // in the gap: the end it is nearest
               {-kPi + 0.01, -track_end},
               {track_end - 0.001, track_end - 0.001}};
  for (const auto& c : cases) {
    p.initial_angle = c.angle;
    CAPTURE(c.angle);
    CHECK(SimMotor(p, 0.05).read() == doctest::Approx(c.reading).epsilon(1e-12));
  }
}

TEST_CASE("the substep converges at first order: halving it halves the speed error against a 10 us reference") {
  // The position of a motor driven open loop integrates every error in when it stuck or broke
  // away, so the speed and each sample's change of position are what the substep decides.
  SimPlantSettings p = *sim_plant_preset("lab-servo");
  p.noise_std = 0.0;  // the same trajectory whatever the substep
  p.quantization = 0.0;
  const double Ts = 0.05;
  struct Trajectory {
    std::vector<double> y, speed;
  };
  const auto trajectory = [&](double substep) {
    SimPlantSettings q = p;
    q.substep = substep;
    SimMotor sim(q, Ts);
    Trajectory t;
    // Small voltages around the break-away, reversing often: it sticks and slips.
    for (int n = 0; n < 200; ++n) {
      t.y.push_back(sim.read());
      t.speed.push_back(sim.speed());
      sim.write(0.7 * test_input(n));
    }
    return t;
  };
  const Trajectory reference = trajectory(1e-5);
  std::vector<double> speed_errors, step_errors;
  for (const double substep : {8e-4, 4e-4, 2e-4, 1e-4}) {
    const Trajectory t = trajectory(substep);
    double speed_error = 0.0, step_error = 0.0;
    for (std::size_t i = 1; i < t.y.size(); ++i) {
      speed_error = std::max(speed_error, std::abs(t.speed[i] - reference.speed[i]));
      step_error = std::max(step_error, std::abs((t.y[i] - t.y[i - 1]) - (reference.y[i] - reference.y[i - 1])));
    }
    MESSAGE("substep " << substep * 1e3 << " ms: largest speed error " << speed_error << " rad/s, largest error of a "
                       << "sample's change of position " << step_error * 1e3 << " mrad");
    speed_errors.push_back(speed_error);
    step_errors.push_back(step_error);
  }
  for (std::size_t i = 1; i < speed_errors.size(); ++i) CHECK(speed_errors[i] < 0.7 * speed_errors[i - 1]);
  CHECK(speed_errors.back() < 0.2 * speed_errors.front());  // three halvings: first order gives 1/8
  CHECK(step_errors.back() < 0.2 * step_errors.front());
  // The default 0.1 ms: a sample's motion within 0.25 mrad, under the preset's 0.38 mrad ADC step.
  CHECK(p.substep == 1e-4);
  CHECK(step_errors.back() < 0.25e-3);
  CHECK(speed_errors.back() < 0.005);
}

TEST_CASE("a runtime change turns the nonlinearities on and off with the state carried over") {
  SimMotor sim(SimPlantSettings{}, 0.05);
  for (int n = 0; n < 10; ++n) sim.write(1.0);
  const double angle = sim.angle();
  SimPlantSettings rig = *sim_plant_preset("lab-servo");
  rig.noise_std = 0.0;
  sim.set_parameters(rig);
  CHECK(sim.angle() == angle);
  CHECK(sim.substeps() == 500);
  for (int n = 0; n < 40; ++n) sim.write(0.0);
  CHECK(sim.speed() == 0.0);  // friction brought it to rest
  CHECK(std::abs(sim.output_angle() - sim.angle()) <= 0.5 * rig.backlash + 1e-15);
  sim.set_parameters(SimPlantSettings{});
  CHECK(sim.substeps() == 1);
  CHECK(sim.output_angle() == sim.angle());
}

TEST_CASE("rig fields are validated and named") {
  SimPlantSettings p = with_friction(0.03, 0.02);
  CHECK(p.validate()->field == "plant.friction.static");
  CHECK(p.validate()->message.find("at least plant.friction.coulomb") != std::string::npos);
  p = with_friction(0.0, 0.0, 0.0);
  CHECK(p.validate()->field == "plant.friction.stribeck_speed");
  for (auto [field, set] : std::vector<std::pair<std::string, double SimPlantSettings::*>>{
           {"plant.dead_zone", &SimPlantSettings::dead_zone},
           {"plant.backlash", &SimPlantSettings::backlash},
           {"plant.sensor_dead_band", &SimPlantSettings::sensor_dead_band},
           {"plant.substep", &SimPlantSettings::substep}}) {
    CAPTURE(field);
    for (const double bad : {-1.0, std::nan(""), 1e9}) {
      p = SimPlantSettings{};
      p.*set = bad;
      REQUIRE(p.validate());
      CHECK(p.validate()->field == field);
    }
  }
  p = SimPlantSettings{};
  p.sensor_dead_band = kPi;  // no track left
  CHECK(p.validate()->field == "plant.sensor_dead_band");
  CHECK(!sim_plant_preset("lab-servo")->validate());
  CHECK(!sim_plant_preset("nonsense"));
}
