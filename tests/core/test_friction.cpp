// The friction-aware model and the hold near the setpoint (docs/algorithms.md section 5).
#include <doctest/doctest.h>

#include <Eigen/Core>

#include <algorithm>
#include <cmath>
#include <random>
#include <vector>

#include "core/friction_model.hpp"
#include "core/loop.hpp"
#include "core/motor.hpp"
#include "drivers/sim/sim_motor.hpp"

using namespace selftune;

namespace {

// A motor-like model with an integrator: A = (1 - z^-1)(1 - 0.8 z^-1), B(1) = 0.088.
constexpr double kA1 = -1.8, kA2 = 0.8, kB1 = 0.045, kB2 = 0.043;
constexpr double kGain = kB1 + kB2;
constexpr double kFrictionVolts = 0.3, kOffsetVolts = 0.12;

/// c sign(v) + d for the model above: B(1) (u0 - f sign(v)).
double friction_term(double motion_sign, bool offset) {
  return kGain * ((offset ? kOffsetVolts : 0.0) - kFrictionVolts * motion_sign);
}

template <int Extra>
void check_recovers_generating_model() {
  ErlsConfig config;
  config.lambda = 1.0;
  config.delta = 1e-12;  // the prior's pull on the estimate is of order delta
  FrictionArx<2, Extra> model;
  model.configure(config, Eigen::Vector4d::Zero());
  std::mt19937 rng(7);
  std::normal_distribution<double> white(0.0, 1.0);
  std::uniform_int_distribution<int> sign(-1, 1);
  double y1 = 0.0, y2 = 0.0, u1 = 0.0, u2 = 0.0;
  for (int n = 0; n < 400; ++n) {
    // The sign term is an input of the regression here, drawn independently, so that the test
    // checks the algebra and not how a plant happens to move.
    const double s = sign(rng);
    const double y = -kA1 * y1 - kA2 * y2 + kB1 * u1 + kB2 * u2 + friction_term(s, Extra == 2);
    Eigen::Vector4d phi(-y1, -y2, u1, u2);
    REQUIRE(model.update(phi, s, y) == ErlsResult::updated);
    y2 = y1;
    y1 = y;
    u2 = u1;
    u1 = white(rng);
  }
  const Eigen::Vector4d linear = model.linear();
  CHECK(linear(0) == doctest::Approx(kA1).epsilon(1e-7));
  CHECK(linear(1) == doctest::Approx(kA2).epsilon(1e-7));
  CHECK(linear(2) == doctest::Approx(kB1).epsilon(1e-7));
  CHECK(linear(3) == doctest::Approx(kB2).epsilon(1e-7));
  const auto [f, u0] = model.volts();
  CHECK(f == doctest::Approx(kFrictionVolts).epsilon(1e-7));
  CHECK(u0 == doctest::Approx(Extra == 2 ? kOffsetVolts : 0.0).epsilon(1e-7));
}

}  // namespace

TEST_CASE("the friction-aware fit recovers a, b, the Coulomb friction and the offset of data the model made") {
  SUBCASE("Coulomb term only") { check_recovers_generating_model<1>(); }
  SUBCASE("Coulomb term and offset") { check_recovers_generating_model<2>(); }
}

TEST_CASE("the loop's friction model uses the sign of y(n-1) - y(n-2), 0 below motion_speed") {
  // A plant that is exactly the model the loop fits, with the sign taken as the loop is
  // documented to take it: a wrong lag or a missing threshold would leave a residual.
  LoopSettings settings;
  settings.mode = Mode::pd;
  settings.identification = true;
  settings.setpoint = 0.3;
  settings.prbs.enabled = true;
  settings.prbs.config.amplitude = 1.0;
  settings.estimator.erls.lambda = 1.0;
  settings.estimator.erls.delta = 1e-9;  // y(n-1) and y(n-2) are nearly collinear: keep the prior's pull small
  settings.estimator.friction_model = true;
  settings.estimator.motion_speed = 0.5;  // rad/s; Ts = 0.05 s: |dy| > 25 mrad counts as motion
  REQUIRE_FALSE(settings.validate());
  SelfTuningLoop<2> loop(settings);
  double y1 = 0.0, y2 = 0.0, u1 = 0.0, u2 = 0.0;
  int moving = 0, resting = 0;
  Sample last;
  for (int n = 0; n < 1500; ++n) {
    const double dy = y1 - y2;
    const bool is_moving = std::abs(dy) > settings.estimator.motion_speed * settings.sample_time;
    const double s = is_moving ? (dy > 0.0 ? 1.0 : -1.0) : 0.0;
    (is_moving ? moving : resting) += 1;
    const double y = -kA1 * y1 - kA2 * y2 + kB1 * u1 + kB2 * u2 + friction_term(s, false);
    const Sample out = loop.step(y);
    last = out;
    y2 = y1;
    y1 = y;
    u2 = u1;
    u1 = out.u;
  }
  CHECK(moving > 100);
  CHECK(resting > 100);  // both branches of the sign were exercised
  CHECK(last.theta[0] == doctest::Approx(kA1).epsilon(1e-6));
  CHECK(last.theta[3] == doctest::Approx(kB2).epsilon(1e-6));
  CHECK(last.friction == doctest::Approx(kFrictionVolts).epsilon(1e-6));
  CHECK(last.offset == 0.0);
}

namespace {

/// The lab-servo preset without noise, in adaptive mode with a pole-placement PID designed from
/// its linear ZOH model (no identification): the friction is all the loop does not know.
struct LabServoLoop {
  LoopSettings settings;
  SimPlantSettings plant = *sim_plant_preset("lab-servo");

  explicit LabServoLoop(double hold_band) {
    plant.noise_std = 0.0;
    settings.mode = Mode::adaptive;
    settings.setpoint = 0.5;
    settings.pole_placement.zeta = 0.9;
    settings.pole_placement.wn = 4.0;
    settings.pole_placement.form = ControllerForm::two_dof;
    settings.pole_placement.hold_band = hold_band;
    const DiscreteModel model = zoh_transfer_function(plant.motor, settings.sample_time);
    settings.estimator.theta0 = {model.den[1], model.den[2], model.num[1], model.num[2]};
  }
};

std::vector<Sample> run(const LoopSettings& settings, SimMotor& sim, SelfTuningLoop<2>& loop, double seconds) {
  std::vector<Sample> out;
  const auto count = static_cast<int>(std::lround(seconds / settings.sample_time));
  for (int n = 0; n < count; ++n) {
    out.push_back(loop.step(sim.read()));
    sim.write(out.back().u);
  }
  return out;
}

double peak_to_peak(const std::vector<Sample>& samples, std::size_t from) {
  double lo = INFINITY, hi = -INFINITY;
  for (std::size_t i = from; i < samples.size(); ++i) {
    lo = std::min(lo, samples[i].y);
    hi = std::max(hi, samples[i].y);
  }
  return hi - lo;
}

}  // namespace

TEST_CASE("the hold near the setpoint: the lab servo stops hunting, parks within the band with nothing integrating, and a new setpoint releases it") {
  SUBCASE("without the hold the integral action hunts against static friction") {
    LabServoLoop rig(0.0);
    SelfTuningLoop<2> loop(rig.settings);
    SimMotor sim(rig.plant, rig.settings.sample_time);
    const std::vector<Sample> s = run(rig.settings, sim, loop, 60.0);
    CHECK(peak_to_peak(s, 400) > 0.02);  // 20-60 s: a stick-slip cycle
    CHECK(std::none_of(s.begin(), s.end(), [](const Sample& x) { return x.holding; }));
  }
  SUBCASE("with a 10 mrad band") {
    LabServoLoop rig(0.01);
    SelfTuningLoop<2> loop(rig.settings);
    SimMotor sim(rig.plant, rig.settings.sample_time);
    const std::vector<Sample> s = run(rig.settings, sim, loop, 30.0);
    const auto first_hold = std::find_if(s.begin(), s.end(), [](const Sample& x) { return x.holding; });
    REQUIRE(first_hold != s.end());
    CHECK(first_hold->t < 5.0);
    // Once parked it stays parked: no slip, the reading does not change, and with the reading
    // constant the output is too (nothing integrates), below what breaks the motor away.
    const auto parked_from = static_cast<std::size_t>(first_hold - s.begin());
    CHECK(std::all_of(s.begin() + static_cast<std::ptrdiff_t>(parked_from), s.end(),
                      [](const Sample& x) { return x.holding; }));
    CHECK(peak_to_peak(s, parked_from + 40) == 0.0);
    CHECK(std::abs(s.back().y - 0.5) < 0.01);
    const Sample& settled = s[s.size() - 100];
    CHECK(std::abs(s.back().u - settled.u) < 1e-9);
    CHECK(std::abs(s.back().u) < rig.plant.dead_zone + rig.plant.friction.static_torque * rig.plant.motor.Ra / rig.plant.motor.Km);

    // A new setpoint releases it on that very sample, and it parks again at the new one.
    LoopSettings next = loop.settings();
    next.setpoint = 1.0;
    REQUIRE(loop.apply(LoopCommand{next}));
    const std::vector<Sample> after = run(next, sim, loop, 15.0);
    CHECK_FALSE(after.front().holding);
    CHECK(after.front().u > 0.1);  // the controller acts again at once (T times the step)
    CHECK(after.back().holding);
    CHECK(std::abs(after.back().y - 1.0) < 0.01);

    // A load beyond static friction applied while it is parked: it breaks away, the hold ends
    // and the integral action brings it back, and the next hold keeps the push: no cycle.
    SimPlantSettings pushed = sim.settings();
    pushed.load_torque = 0.08;  // beyond static friction (0.03 N m): the load drives it away
    sim.set_parameters(pushed);
    const std::vector<Sample> pushed_run = run(next, sim, loop, 10.0);
    CHECK(peak_to_peak(pushed_run, pushed_run.size() / 2) < 0.005);  // no cycle: it settles
    CHECK(std::abs(pushed_run.back().y - 1.0) < 0.02);                 // within twice the band
    CHECK(std::abs(pushed_run.back().u) > 0.5);  // against the load
  }
  SUBCASE("never while the PRBS runs: identification needs the excitation") {
    LabServoLoop rig(0.01);
    rig.settings.prbs.enabled = true;
    SelfTuningLoop<2> loop(rig.settings);
    SimMotor sim(rig.plant, rig.settings.sample_time);
    const std::vector<Sample> s = run(rig.settings, sim, loop, 20.0);
    CHECK(std::none_of(s.begin(), s.end(), [](const Sample& x) { return x.holding; }));
  }
}

TEST_CASE("friction compensation and the friction settings are validated by name") {
  LoopSettings s;
  s.pole_placement.friction_compensation = true;
  s.pole_placement.hold_band = 0.01;
  auto e = s.validate();
  REQUIRE(e);
  CHECK(e->field == "pole_placement.friction_compensation");  // needs the friction model
  s.estimator.friction_model = true;
  CHECK_FALSE(s.validate());
  s.pole_placement.hold_band = 0.0;
  e = s.validate();
  REQUIRE(e);
  CHECK(e->field == "pole_placement.friction_compensation");  // needs a band to fade out in
  s.pole_placement.hold_band = 2.0;
  e = s.validate();
  REQUIRE(e);
  CHECK(e->field == "pole_placement.hold_band");
  s.pole_placement.hold_band = 1e-9;  // a sign function of the noise: it chatters
  e = s.validate();
  REQUIRE(e);
  CHECK(e->field == "pole_placement.hold_band");
  CHECK(e->message.find("0.0001") != std::string::npos);
  s.pole_placement.hold_band = 1e-4;
  CHECK_FALSE(s.validate());
  s = LoopSettings{};
  s.estimator.offset_model = true;
  e = s.validate();
  REQUIRE(e);
  CHECK(e->field == "estimator.offset_model");
  s = LoopSettings{};
  s.estimator.friction_model = true;
  s.estimator.method = EstimatorMethod::iv;
  e = s.validate();
  REQUIRE(e);
  CHECK(e->field == "estimator.friction_model");
  s = LoopSettings{};
  s.estimator.motion_speed = NAN;
  e = s.validate();
  REQUIRE(e);
  CHECK(e->field == "estimator.motion_speed");
}

TEST_CASE("the hold on a motor without friction and a noisy sensor does no harm") {
  // The paper's motor, which nothing holds at rest, read with 10 mrad of white noise: the
  // loop passes the noise on to the motor, and a hold that froze the output let it coast off
  // (steps overshot 10-50 %). The hold keeps the law's action: its steps match the law's.
  const auto worst_deviation = [](double hold_band, std::uint64_t seed) {
    SimPlantSettings plant;
    plant.noise_std = 0.01;
    plant.seed = seed;
    LoopSettings settings;
    settings.mode = Mode::adaptive;
    settings.setpoint = 1.0;
    settings.pole_placement.form = ControllerForm::two_dof;
    settings.pole_placement.hold_band = hold_band;
    const DiscreteModel model = zoh_transfer_function(plant.motor, settings.sample_time);
    settings.estimator.theta0 = {model.den[1], model.den[2], model.num[1], model.num[2]};
    SelfTuningLoop<2> loop(settings);
    SimMotor sim(plant, settings.sample_time);
    double worst = 0.0;  // the largest |angle - r| from 3 s after each step on
    int held = 0;
    for (const double setpoint : {1.0, 2.0, 0.5, 1.5}) {
      LoopSettings next = loop.settings();
      next.setpoint = setpoint;
      REQUIRE(loop.apply(LoopCommand{next}));
      for (int n = 0; n < 200; ++n) {  // 10 s
        const Sample s = loop.step(sim.read());
        sim.write(s.u);
        held += s.holding ? 1 : 0;
        if (n >= 60) worst = std::max(worst, std::abs(sim.output_angle() - setpoint));
      }
    }
    return std::pair{worst, held};
  };
  for (std::uint64_t seed = 1; seed <= 5; ++seed) {
    CAPTURE(seed);
    const auto [law, law_held] = worst_deviation(0.0, seed);
    const auto [hold, held] = worst_deviation(0.01, seed);
    MESSAGE("seed " << seed << ": worst |angle - r| after 3 s " << law << " rad without the hold, " << hold
                    << " rad with it (" << held << " samples held)");
    CHECK(law_held == 0);
    CHECK(hold < law + 0.005);
  }
}

TEST_CASE("a band wider than the step does not hold the motor mid-transient") {
  // The ideal motor, no noise, the law designed from its model: a 0.3 rad band on a 0.3 rad
  // step. Rest is at most 10 mrad of travel over the hold time, whatever the band, so the hold
  // waits for the motor to stop, which it does at the setpoint.
  SimPlantSettings plant;
  LoopSettings settings;
  settings.mode = Mode::adaptive;
  settings.setpoint = 1.0;
  settings.pole_placement.zeta = 0.9;
  settings.pole_placement.wn = 4.0;
  settings.pole_placement.form = ControllerForm::two_dof;
  settings.pole_placement.hold_band = 0.3;
  const DiscreteModel model = zoh_transfer_function(plant.motor, settings.sample_time);
  settings.estimator.theta0 = {model.den[1], model.den[2], model.num[1], model.num[2]};
  SelfTuningLoop<2> loop(settings);
  SimMotor sim(plant, settings.sample_time);
  std::vector<Sample> s = run(settings, sim, loop, 10.0);
  LoopSettings next = loop.settings();
  next.setpoint = 1.3;
  REQUIRE(loop.apply(LoopCommand{next}));
  s = run(next, sim, loop, 10.0);
  const auto first_hold = std::find_if(s.begin(), s.end(), [](const Sample& x) { return x.holding; });
  REQUIRE(first_hold != s.end());
  CHECK(first_hold->t - s.front().t > 1.0);      // not 0.5 s after the step, in the transient
  CHECK(std::abs(first_hold->y - 1.3) < 0.006);  // it had arrived (2 % of the step)
  CHECK(std::abs(s.back().y - 1.3) < 0.006);
}
