// The lab-servo rig as an external plant (issue 10): tests/plants/lab_servo_plant.py, the
// simulator's "lab-servo" preset re-implemented in Python from docs/simulator.md, against the
// built-in simulator. Without noise both are driven with the same inputs, open loop and in the
// closed loop of lab-servo-adaptive-step, and must agree; with noise, lab-servo-adaptive-step on
// the Python plant must show the figures tests/server/test_scenarios.cpp asserts on the built-in one.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <numbers>
#include <optional>
#include <string>
#include <vector>

#include "drivers/external/external_driver.hpp"
#include "drivers/sim/sim_motor.hpp"
#include "server/experiment.hpp"
#include "server/runner.hpp"

using namespace selftune;

namespace {

const std::string kSource = SELFTUNE_SOURCE_DIR;
const std::string kPlant = kSource + "/tests/plants/lab_servo_plant.py";
constexpr double kTs = 0.05;
const std::vector<std::string> kNoiseOff = {"--set", "noise_std=0"};
const std::vector<std::string> kUnquantized = {"--set", "noise_std=0", "--set", "quantization=0"};

std::vector<std::string> python_command(const std::vector<std::string>& args) {
  std::vector<std::string> command = {"python3", kPlant};
  command.insert(command.end(), args.begin(), args.end());
  return command;
}

SimPlantSettings preset_without_noise() {
  SimPlantSettings p = *sim_plant_preset("lab-servo");
  p.noise_std = 0.0;
  return p;
}

/// Open-loop input sequences, each for one part of the rig. The preset breaks away at
/// 0.1 + 0.030 Ra / Km = 0.505 V, keeps moving above 0.1 + 0.023 Ra / Km = 0.41 V, has 1 degree
/// of play and a potentiometer whose track ends 5 degrees short of +-pi.
struct Sequence {
  std::string name;
  std::vector<double> u;
};

void hold(std::vector<double>& u, double volts, int samples) { u.insert(u.end(), static_cast<std::size_t>(samples), volts); }

std::vector<Sequence> sequences() {
  std::vector<Sequence> s;
  {  // Up a staircase through the break-away, down through the kinetic threshold; then negative.
    std::vector<double> u;
    for (const double sign : {1.0, -1.0}) {
      for (const double volts : {0.2, 0.45, 0.49, 0.52, 0.6, 0.45, 0.42, 0.38, 0.0}) hold(u, sign * volts, 12);
    }
    s.push_back({"break-away staircase", u});
  }
  {  // Reversals: a square wave whose every turn takes up the play, at two amplitudes.
    std::vector<double> u;
    for (int k = 0; k < 12; ++k) hold(u, (k % 2 ? -1.0 : 1.0) * (k < 6 ? 0.7 : 1.5), 4 + k % 3);
    s.push_back({"reversing through the backlash", u});
  }
  {  // Pulses: the rotor coasts to rest and sticks between them; a held 0.3 V does not move it again.
    std::vector<double> u;
    for (int k = 0; k < 6; ++k) {
      hold(u, (k % 3 == 2 ? -1.0 : 1.0) * (0.8 + 0.3 * k), 2);
      hold(u, k % 2 ? 0.3 : 0.0, 10);
    }
    s.push_back({"pulses that stick", u});
  }
  {  // PRBS-like levels around the break-away, switching every one to three samples.
    static constexpr double levels[] = {0.9, -0.55, 0.62, -1.2, 0.48, -0.7, 1.1, -0.46};
    std::vector<double> u;
    for (int n = 0; n < 160; ++n) u.push_back(levels[(n * 7 / 13) % 8]);
    s.push_back({"PRBS-like", u});
  }
  {  // More than a turn each way at 5 rad/s: the potentiometer wraps and reads its track's ends in the gap.
    std::vector<double> u;
    hold(u, 1.0, 30);
    hold(u, -1.0, 50);
    s.push_back({"round the potentiometer's gap", u});
  }
  // One run through them all (a Python start costs up to a second on a loaded machine), each
  // followed by 1 s at 0 V: the rotor comes to rest (0.23 s time constant) and sticks.
  for (Sequence& sequence : s) hold(sequence.u, 0.0, 20);
  return s;
}

/// All the sequences in one: the input of an open-loop run.
std::vector<double> all_inputs() {
  std::vector<double> u;
  for (const Sequence& s : sequences()) u.insert(u.end(), s.u.begin(), s.u.end());
  return u;
}

/// What the built-in simulator did in an open-loop run: its readings and, per sequence, its state.
struct BuiltinRun {
  std::vector<double> y;         ///< y(0) .. y(N)
  std::vector<int> stuck;        ///< samples that ended with the rotor stuck
  std::vector<int> in_play;      ///< samples that ended with the motor inside the backlash's play
  std::vector<double> travel;    ///< max - min of the motor angle, rad
};

/// The built-in simulator under all_inputs(), each held one sample.
BuiltinRun builtin_open_loop(const SimPlantSettings& p) {
  SimMotor motor(p, kTs);
  BuiltinRun run;
  run.y.push_back(motor.read());
  for (const Sequence& s : sequences()) {
    int stuck = 0, in_play = 0;
    double low = motor.angle(), high = motor.angle();
    for (const double volts : s.u) {
      motor.write(volts);
      run.y.push_back(motor.read());
      stuck += motor.stuck();
      in_play += std::abs(motor.angle() - motor.output_angle()) < p.backlash / 2.0 - 1e-9;
      low = std::min(low, motor.angle());
      high = std::max(high, motor.angle());
    }
    run.stuck.push_back(stuck);
    run.in_play.push_back(in_play);
    run.travel.push_back(high - low);
  }
  return run;
}

/// The Python plant under all_inputs() through the external plant protocol (ExternalDriver, as
/// `selftune run` drives it): the child prints y(0), reads u(n), prints y(n+1).
std::vector<double> python_open_loop(const std::vector<std::string>& args) {
  const std::vector<double> u = all_inputs();
  ExternalDriver plant({python_command(args), 10.0}, kTs, ExternalTiming::lockstep);
  plant.configure();
  plant.activate();
  std::vector<double> y;
  for (std::size_t n = 0; n <= u.size(); ++n) {
    const Reading r = plant.read();
    REQUIRE_MESSAGE(r.status == IoStatus::ok, plant.last_fault());
    y.push_back(r.value);
    if (n < u.size()) REQUIRE(plant.write(u[n]) == IoStatus::ok);
  }
  plant.deactivate();
  return y;
}

struct Difference {
  double position = 0.0;  ///< largest |y_a(n) - y_b(n)|, rad
  double motion = 0.0;    ///< largest difference of a sample's change of position y(n) - y(n-1), rad
};

/// Over samples [begin, end) of two open-loop runs.
Difference difference(const std::vector<double>& a, const std::vector<double>& b, std::size_t begin, std::size_t end) {
  REQUIRE(a.size() == b.size());
  REQUIRE(end <= a.size());
  Difference d;
  for (std::size_t n = begin; n < end; ++n) {
    d.position = std::max(d.position, std::abs(a[n] - b[n]));
    if (n > 0) d.motion = std::max(d.motion, std::abs((a[n] - a[n - 1]) - (b[n] - b[n - 1])));
  }
  return d;
}

Difference difference(const std::vector<double>& a, const std::vector<double>& b) { return difference(a, b, 0, a.size()); }

Experiment shipped_lab_servo() { return load_experiment(kSource + "/experiments/lab-servo-adaptive-step.json"); }

Experiment on_python(Experiment ex, const std::vector<std::string>& args) {
  ex.external = ExternalPlantConfig{python_command(args), 10.0};
  return ex;
}

struct Recorded {
  RunSummary summary;
  std::vector<Sample> samples;
};

Recorded run(const Experiment& ex) {
  Recorded r;
  r.summary = run_experiment(ex, [&r](const Sample& s) { r.samples.push_back(s); });
  return r;
}

std::optional<double> handover(const Recorded& r) {
  for (const Sample& x : r.samples) {
    if (x.active == ActiveController::adaptive) return x.t;
  }
  return std::nullopt;
}

}  // namespace

// Tolerances. Without noise the two plants differ only where docs/simulator.md leaves a choice
// open: while the rotor sticks, the Python plant evolves the current at zero speed exactly, the
// simulator by the ZOH of the whole motor with the friction held at its value at the substep's
// start (angle and speed then put back), about 1e-9 A apart. Measured over the sequences: at
// most 1.3e-7 rad apart unquantized, and the same converter reading in every sample. A modelling
// mistake shows in milliradians: a backlash of 1.5 degrees instead of 1, 4.6 mrad; a break-away
// 5 % off, 0.37-0.55 rad; a Stribeck speed halved, 67 mrad (test case "... catches modelling mistakes").
//   unquantized: 1e-6 rad, 8 times what was measured, 1/380 of a converter step;
//   the preset as it is (14-bit converter): one converter step, 0.38 mrad, in case a reading sits
//   on a step's edge where 1e-7 rad decides.
constexpr double kUnquantizedTolerance = 1e-6;
const double kQuantum = 2.0 * std::numbers::pi / 16384;
const double kReadingTolerance = kQuantum * (1 + 1e-9);

TEST_CASE("lab_servo_plant.py without noise follows the built-in lab-servo open loop: break-away, backlash, sticking, the gap") {
  const SimPlantSettings preset = preset_without_noise();
  REQUIRE(preset.quantization == doctest::Approx(kQuantum).epsilon(1e-15));
  SimPlantSettings unquantized = preset;
  unquantized.quantization = 0.0;
  const BuiltinRun builtin = builtin_open_loop(preset);
  const std::vector<double> exact_builtin = builtin_open_loop(unquantized).y;
  const std::vector<double> read = python_open_loop(kNoiseOff);
  const std::vector<double> exact = python_open_loop(kUnquantized);
  std::size_t begin = 1;
  const std::vector<Sequence> all = sequences();
  for (std::size_t i = 0; i < all.size(); ++i) {
    const Sequence& s = all[i];
    INFO(s.name);
    const std::size_t end = begin + s.u.size();
    // The sequences do what their names say, on the built-in simulator.
    if (i == 0 || i == 2) CHECK(builtin.stuck[i] > 40);
    if (i == 1 || i == 3) CHECK(builtin.in_play[i] > 10);
    if (i == 4) CHECK(builtin.travel[i] > 2.0 * std::numbers::pi);
    const Difference d_read = difference(read, builtin.y, begin, end);
    const Difference d_exact = difference(exact, exact_builtin, begin, end);
    MESSAGE(s.name << " (" << s.u.size() << " samples, " << builtin.stuck[i] << " stuck, " << builtin.in_play[i]
                   << " in the play): readings max |dy| " << d_read.position << " rad; unquantized max |dy| "
                   << d_exact.position << " rad, max |d(dy)| " << d_exact.motion << " rad");
    CHECK(d_read.position <= kReadingTolerance);
    CHECK(d_exact.position <= kUnquantizedTolerance);
    begin = end;
  }
  CHECK(read[0] == builtin.y[0]);
}

TEST_CASE("lab_servo_plant.py with a 10 us substep agrees with the simulator's 0.1 ms within its documented first-order error") {
  // docs/simulator.md "Convergence of the substep": at the default 0.1 ms a sample's change of
  // position is 0.17 mrad off a 10 us reference on its sequence. The Python plant at 10 us is
  // such a reference, computed independently. Measured here: 0.24 mrad per sample, and 1.3 mrad
  // of position (an open-loop position integrates every timing error). Round the potentiometer's
  // gap the motion is not compared: where one plant already reads the track's end and the other
  // not yet, their offset in position shows as a difference of motion.
  SimPlantSettings unquantized = preset_without_noise();
  unquantized.quantization = 0.0;
  std::vector<std::string> fine = kUnquantized;
  fine.insert(fine.end(), {"--set", "substep=1e-5"});
  const std::vector<double> python = python_open_loop(fine);
  const std::vector<double> builtin = builtin_open_loop(unquantized).y;
  std::size_t begin = 1;
  for (const Sequence& s : sequences()) {
    INFO(s.name);
    const Difference d = difference(python, builtin, begin, begin + s.u.size());
    MESSAGE("Python at 10 us against the simulator at 0.1 ms, " << s.name << ": max |dy| " << d.position
            << " rad, max |d(dy)| " << d.motion << " rad");
    if (s.name != "round the potentiometer's gap") CHECK(d.motion <= 0.5e-3);
    CHECK(d.position <= 2e-3);
    begin += s.u.size();
  }
}

TEST_CASE("the open-loop comparison catches modelling mistakes in the Python plant") {
  // Each mistake, made on purpose through the plant's --set, must fail the check of the first
  // test case by a clear margin: the tolerances above would not let it pass.
  const SimPlantSettings preset = preset_without_noise();
  struct Mistake {
    std::string what;
    std::string set;
  };
  const std::vector<Mistake> mistakes = {
      {"backlash doubled (2 degrees)", "backlash=0.03490658503988659"},
      {"backlash 1.5 degrees", "backlash=0.02617993877991494"},
      {"break-away at 0.525 V instead of 0.505 (static friction 5 % high)", "static=0.0315"},
      {"break-away at 0.485 V (static friction 5 % low)", "static=0.0285"},
      {"no dead zone", "dead_zone=0"},
      {"Stribeck speed halved", "stribeck_speed=0.05"},
      {"Coulomb friction 5 % high", "coulomb=0.02415"},
      {"a 20 degree gap in the potentiometer's track", "sensor_dead_band=0.3490658503988659"},
      {"rotor inertia 10 % high", "Jm=0.00209"},
  };
  const std::vector<double> builtin = builtin_open_loop(preset).y;
  for (const Mistake& m : mistakes) {
    INFO(m.what);
    const Difference d = difference(python_open_loop({"--set", "noise_std=0", "--set", m.set}), builtin);
    MESSAGE(m.what << ": max |dy| " << d.position << " rad, " << d.position / kReadingTolerance << " times the tolerance");
    CHECK(d.position > 5.0 * kReadingTolerance);
  }
}

TEST_CASE("lab_servo_plant.py without noise: lab-servo-adaptive-step as on the built-in simulator") {
  Experiment builtin_ex = shipped_lab_servo();
  builtin_ex.plant.noise_std = 0.0;
  const Recorded builtin = run(builtin_ex);
  const Recorded python = run(on_python(shipped_lab_servo(), kNoiseOff));
  REQUIRE_FALSE(python.summary.fault);
  REQUIRE(python.samples.size() == builtin.samples.size());
  // The closed loop amplifies any difference: once one reading differs by a converter step
  // (measured: at t = 22 s, under the PRBS, from the 1e-7 rad the plants differ by), the runs
  // part, and in the stick-slip hunting of the hold (issue 10) they end up to 35 mrad apart, the
  // limit cycle's own size. So the readings are compared sample by sample over the first 20 s,
  // the rise of the PRBS amplitude, the identification and the hand-over (13.9 s): the same
  // readings there (a backlash of 1.5 degrees is 4 mrad off within 5 s, a break-away 5 % off
  // 23 mrad). After it, the figures of the first adaptive step.
  double early = 0.0, overall = 0.0;
  std::optional<std::size_t> first;
  for (std::size_t n = 0; n < builtin.samples.size(); ++n) {
    const double dy = std::abs(python.samples[n].y - builtin.samples[n].y);
    if (dy > 0.0 && !first) first = n;
    if (builtin.samples[n].t < 20.0) early = std::max(early, dy);
    overall = std::max(overall, dy);
  }
  MESSAGE("closed loop without noise: the readings agree up to sample " << (first ? *first : builtin.samples.size())
          << "; max |dy| " << early << " rad before 20 s, " << overall << " rad over the run");
  CHECK(early <= kReadingTolerance);
  REQUIRE(handover(builtin));
  CHECK(handover(python) == handover(builtin));
  REQUIRE(python.summary.steps.size() == 3);
  REQUIRE(builtin.summary.steps.size() == 3);
  const StepFigures& a = python.summary.steps[1];
  const StepFigures& b = builtin.summary.steps[1];
  MESSAGE("step 0.5 -> 1.5 rad: overshoot " << a.overshoot_pct << " % (built-in " << b.overshoot_pct << " %), settling "
          << a.settling_time.value_or(-1) << " s (built-in " << b.settling_time.value_or(-1) << " s)");
  // Measured 0.56 % against 0.52 %, 1.7 s both. Tried by hand: a doubled backlash, no dead zone, a
  // Stribeck speed halved or a break-away 10 % high move them by 0.5-1.1 % or 0.15-0.3 s (or it never settles).
  CHECK(std::abs(a.overshoot_pct - b.overshoot_pct) <= 0.25);
  REQUIRE(a.settling_time);
  REQUIRE(b.settling_time);
  CHECK(std::abs(*a.settling_time - *b.settling_time) <= kTs + 1e-9);
}

TEST_CASE("lab-servo-adaptive-step on lab_servo_plant.py with noise: the figures of the built-in lab servo hold") {
  // The figures tests/server/test_scenarios.cpp asserts for the built-in preset over seeds 1-10
  // ("lab-servo-adaptive-step: the auto PRBS finds the break-away ..."), here with
  // the Python plant's own 2 mrad of noise (Python's generator, other sequences than the
  // simulator's).
  constexpr double kBreakAway = 0.505;
  struct Range {
    double low = INFINITY, high = -INFINITY;
    void add(double x) { low = std::min(low, x), high = std::max(high, x); }
  } amplitude, handover_at, overshoot_up, settling_up, overshoot_down;
  int meeting = 0, hunting = 0;
  for (int seed = 1; seed <= 10; ++seed) {
    CAPTURE(seed);
    const Experiment ex = on_python(shipped_lab_servo(), {"--seed", std::to_string(seed)});
    std::optional<double> first_update_amplitude, first_update_y, adaptive_at;
    int held_before_update = 0;
    double max_amplitude = 0.0;
    const RunSummary s = run_experiment(ex, [&](const Sample& x) {
      max_amplitude = std::max(max_amplitude, x.prbs_amplitude);
      if (x.ident == IdentState::updating && !first_update_amplitude) {
        first_update_amplitude = x.prbs_amplitude;
        first_update_y = x.y;
      }
      if (x.ident == IdentState::no_response && !first_update_amplitude) ++held_before_update;
      if (x.active == ActiveController::adaptive && !adaptive_at) adaptive_at = x.t;
    });
    REQUIRE_FALSE(s.fault);
    REQUIRE(first_update_amplitude);
    REQUIRE(adaptive_at);
    REQUIRE(s.steps.size() == 3);
    amplitude.add(*first_update_amplitude);
    handover_at.add(*adaptive_at);
    overshoot_up.add(s.steps[1].overshoot_pct);
    overshoot_down.add(s.steps[2].overshoot_pct);
    if (s.steps[1].settling_time) settling_up.add(*s.steps[1].settling_time);
    CHECK(*first_update_amplitude > 0.3);
    CHECK(std::abs(*first_update_y) > 0.05);
    CHECK(*first_update_amplitude < 1.5 * 1.5 * kBreakAway);
    CHECK(held_before_update > 60);
    CHECK(max_amplitude <= ex.settings.prbs.max_amplitude);
    CHECK(*adaptive_at <= 30.0);
    // Each seed within the bounds of its worst case measured over 80 built-in and 30 Python
    // seeds (one late slip: 8-12 % overshoot, 4.3-6.75 s; docs/algorithms.md section 9), and
    // most seeds within the figures: 26 of 30 Python seeds, 77 of 80 built-in.
    // Since the hand-over moved from 15.5-18.6 s to 13.9 s (convergence by uncertainty,
    // docs/algorithms.md section 8.1) one seed (8) ends the minute's hold hunting by up to
    // 20 mrad against the backlash (section 9's limit cycle), just past the 2 % band.
    bool meets_figures = true;
    for (std::size_t i = 1; i < s.steps.size(); ++i) {
      CAPTURE(i);
      CHECK(s.steps[i].overshoot_pct <= 12.5);
      if (!s.steps[i].settling_time) {
        ++hunting;
        CHECK(std::abs(s.steps[i].steady_state_error) < 0.02);
        meets_figures = false;
        continue;
      }
      CHECK(*s.steps[i].settling_time <= 7.0);
      meets_figures = meets_figures && s.steps[i].overshoot_pct <= 5.0 && *s.steps[i].settling_time <= 3.0 &&
                      std::abs(s.steps[i].steady_state_error) <= 0.010;
    }
    meeting += meets_figures ? 1 : 0;
  }
  CHECK(meeting >= 8);  // seeds 1-10: 9 (8 hunts at the end of the hold)
  CHECK(hunting <= 1);
  MESSAGE("seeds 1-10: amplitude at the first update " << amplitude.low << "-" << amplitude.high << " V, hand-over "
          << handover_at.low << "-" << handover_at.high << " s, step 0.5 -> 1.5 rad overshoot " << overshoot_up.low << "-"
          << overshoot_up.high << " %, settling " << settling_up.low << "-" << settling_up.high
          << " s, step 1.5 -> 0.5 rad overshoot " << overshoot_down.low << "-" << overshoot_down.high << " %, "
          << meeting << " of 10 within every figure of issue 10");
}
