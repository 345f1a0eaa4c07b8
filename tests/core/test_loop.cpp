// SelfTuningLoop against the independent reference simulation and closed-loop properties.
#include <doctest/doctest.h>

#include <fstream>
#include <map>
#include <sstream>

#include "core/loop.hpp"
#include "drivers/sim/sim_motor.hpp"

using namespace selftune;

namespace {

std::vector<std::map<std::string, double>> read_reference() {
  std::ifstream in(std::string(SELFTUNE_SOURCE_DIR) + "/tests/golden/paper_scenario.csv");
  REQUIRE(in);
  std::string line;
  std::getline(in, line);
  std::vector<std::string> names;
  std::stringstream header(line);
  for (std::string name; std::getline(header, name, ',');) names.push_back(name);
  std::vector<std::map<std::string, double>> rows;
  while (std::getline(in, line)) {
    std::stringstream fields(line);
    std::map<std::string, double> row;
    std::size_t i = 0;
    for (std::string field; std::getline(fields, field, ','); ++i) row[names.at(i)] = std::stod(field);
    rows.push_back(row);
  }
  return rows;
}

/// Runs the paper scenario: r = 1 from t = 0, PRBS + ERLS on for samples 100..499.
std::vector<Sample> paper_scenario(int samples, double delta = 1e-3) {
  LoopSettings settings;
  settings.setpoint = 1.0;
  settings.estimator.erls.delta = delta;
  SelfTuningLoop<2> loop(settings);
  SimMotor sim(SimPlantSettings{}, settings.sample_time);
  std::vector<Sample> out;
  for (int n = 0; n < samples; ++n) {
    if (n == 100 || n == 500) {
      LoopCommand command{loop.settings()};
      command.settings.identification = n == 100;
      command.settings.prbs.enabled = n == 100;
      REQUIRE(loop.apply(command));
    }
    const Sample s = loop.step(sim.read());
    sim.write(s.u);
    out.push_back(s);
  }
  return out;
}

}  // namespace

TEST_CASE("paper scenario matches the independent reference simulation sample by sample") {
  const auto reference = read_reference();
  REQUIRE(reference.size() == 601);
  const auto samples = paper_scenario(601);
  // The reference prints 10 significant digits (e to 7): a relative tolerance at that level, plus
  // an absolute floor of 1e-12 of each column's magnitude for values that are rounding noise.
  const std::map<std::string, double> scale = {{"y", 1.1}, {"u", 3.0}, {"a1", 1.9}, {"a2", 0.9},
                                               {"b1", 0.05}, {"b2", 0.05}, {"e", 1.0}, {"prbs", 0.3}};
  for (std::size_t n = 0; n < reference.size(); ++n) {
    const auto& ref = reference[n];
    const Sample& s = samples[n];
    const std::map<std::string, double> ours = {{"y", s.y},        {"u", s.u},        {"prbs", s.prbs},
                                                {"a1", s.theta[0]}, {"a2", s.theta[1]}, {"b1", s.theta[2]},
                                                {"b2", s.theta[3]}, {"e", s.e}};
    CHECK(s.t == doctest::Approx(ref.at("t")).epsilon(1e-12));
    CHECK(s.r == ref.at("r"));
    for (const auto& [name, value] : ours) {
      const double expected = ref.at(name);
      const double relative = name == "e" ? 1e-6 : 1e-9;
      INFO("t = " << s.t << " column " << name << " ours " << value << " reference " << expected);
      CHECK(std::abs(value - expected) <= relative * std::abs(expected) + 1e-12 * scale.at(name));
    }
  }
  // The checkpoints of docs/algorithms.md section 7.
  CHECK(samples[100].u == doctest::Approx(0.3000001).epsilon(1e-7));
  CHECK(samples[100].e == doctest::Approx(0.9999994).epsilon(1e-7));
}

TEST_CASE("paper scenario: estimates at 25 s equal the reference values to every printed digit") {
  const auto samples = paper_scenario(501);
  const Sample& s = samples[499];  // the last update, t = 24.95; frozen from 25 s
  CHECK(samples[500].theta == s.theta);
  CHECK(s.theta[0] == doctest::Approx(-1.805670).epsilon(5e-7 / 1.805670));
  CHECK(s.theta[1] == doctest::Approx(0.805670).epsilon(5e-7 / 0.805670));
  CHECK(s.theta[2] == doctest::Approx(0.0447537).epsilon(5e-8 / 0.0447537));
  CHECK(s.theta[3] == doctest::Approx(0.0430352).epsilon(5e-8 / 0.0430352));
  // Within 5e-5 of the exact ZOH values; the residual is the dropped b3.
  const DiscreteModel m = zoh_transfer_function(MotorParams{}, 0.05);
  CHECK(std::abs(s.theta[0] - m.den[1]) < 5e-5);
  CHECK(std::abs(s.theta[1] - m.den[2]) < 5e-5);
  CHECK(std::abs(s.theta[2] - m.num[1]) < 5e-5);
  CHECK(std::abs(s.theta[3] - m.num[2]) < 5e-5);
}

namespace {

/// Seconds from the start of ERLS (sample 100) after which the largest relative error against
/// `truth` stays below `bound`.
double convergence_time(const std::vector<Sample>& samples, const double (&truth)[4], double bound) {
  int last_above = 99;
  for (int n = 100; n < 500; ++n) {
    double worst = 0;
    for (int i = 0; i < 4; ++i) worst = std::max(worst, std::abs(samples[n].theta[i] - truth[i]) / std::abs(truth[i]));
    if (worst >= bound) last_above = n;
  }
  return (last_above + 1 - 100) * 0.05;
}

}  // namespace

TEST_CASE("paper scenario convergence times for delta = 1e-2, 1e-3, 1e-4 (docs/algorithms.md table)") {
  // The table's numbers are reproduced exactly against the paper's printed eq-13 parameters.
  const double eq13[4] = {-1.806, 0.8056, 0.04475, 0.043};
  const DiscreteModel m = zoh_transfer_function(MotorParams{}, 0.05);
  const double exact[4] = {m.den[1], m.den[2], m.num[1], m.num[2]};
  struct Row {
    double delta, t5, t2, t5_exact;
  };
  // Against the exact ZOH values only one entry moves, by one sample: at delta = 1e-2 the error
  // at t = 3.40 s is 0.049998 against eq 13 but 0.05004 against the exact model.
  for (const Row& row : {Row{1e-2, 3.40, 4.30, 3.45}, Row{1e-3, 1.55, 2.30, 1.55}, Row{1e-4, 0.50, 0.55, 0.50}}) {
    const auto samples = paper_scenario(500, row.delta);
    INFO("delta " << row.delta);
    CHECK(convergence_time(samples, eq13, 0.05) == doctest::Approx(row.t5).epsilon(1e-9));
    CHECK(convergence_time(samples, eq13, 0.02) == doctest::Approx(row.t2).epsilon(1e-9));
    CHECK(convergence_time(samples, exact, 0.05) == doctest::Approx(row.t5_exact).epsilon(1e-9));
    CHECK(convergence_time(samples, exact, 0.02) == doctest::Approx(row.t2).epsilon(1e-9));
  }
}

TEST_CASE("PD step on the true plant: no overshoot, 2 % settling in 1.05 s") {
  LoopSettings settings;
  settings.setpoint = 1.0;
  SelfTuningLoop<2> loop(settings);
  SimMotor sim(SimPlantSettings{}, 0.05);
  double peak = 0;
  int last_outside = -1;
  for (int n = 0; n < 200; ++n) {
    const Sample s = loop.step(sim.read());
    sim.write(s.u);
    peak = std::max(peak, s.y);
    if (std::abs(s.y - 1.0) > 0.02) last_outside = n;
  }
  CHECK(peak <= 1.0);
  CHECK((last_outside + 1) * 0.05 == doctest::Approx(1.05));
}

namespace {

struct StepResult {
  double overshoot_pct;
  double settling_s;
  double max_abs_u;
  double final_error;
};

/// A 1 rad step with the pole-placement controller fixed at a given model (identification off).
StepResult fixed_design_step(const std::array<double, 4>& model, double zeta, double wn, ControllerForm form,
                             double limit, double seconds = 10.0, double load = 0.0) {
  LoopSettings settings;
  settings.mode = Mode::adaptive;
  settings.voltage_limit = limit;
  settings.estimator.theta0 = {model[0], model[1], model[2], model[3]};
  settings.pole_placement.zeta = zeta;
  settings.pole_placement.wn = wn;
  settings.pole_placement.form = form;
  settings.setpoint = 1.0;
  SelfTuningLoop<2> loop(settings);
  SimPlantSettings plant;
  plant.voltage_limit = limit;
  plant.load_torque = load;
  SimMotor sim(plant, 0.05);
  StepResult r{0, 0, 0, 0};
  int last_outside = -1;
  const int samples = static_cast<int>(seconds / 0.05);
  for (int n = 0; n < samples; ++n) {
    const Sample s = loop.step(sim.read());
    REQUIRE(s.active == ActiveController::adaptive);
    sim.write(s.u);
    r.overshoot_pct = std::max(r.overshoot_pct, 100.0 * (s.y - 1.0));
    r.max_abs_u = std::max(r.max_abs_u, std::abs(s.u));
    if (std::abs(s.y - 1.0) > 0.02) last_outside = n;
    r.final_error = 1.0 - s.y;
  }
  r.settling_s = (last_outside + 1) * 0.05;
  return r;
}

}  // namespace

TEST_CASE("reference design on the true plant: 5.47 % overshoot, 1.70 s settling (no saturation)") {
  const auto r = fixed_design_step({-1.806, 0.8056, 0.04475, 0.043}, 1.0, 2.0, ControllerForm::paper, 1000.0);
  CHECK(r.overshoot_pct == doctest::Approx(5.47).epsilon(0.001 / 5.47 * 5));
  CHECK(r.settling_s == doctest::Approx(1.70));
  // The first sample puts beta0 volts per radian on the motor: over the 10 V limit.
  CHECK(r.max_abs_u == doctest::Approx(11.3645).epsilon(1e-5));
  // Overshoot grows with wn: about 23 % at wn = 4.
  const auto fast = fixed_design_step({-1.806, 0.8056, 0.04475, 0.043}, 1.0, 4.0, ControllerForm::paper, 1000.0);
  CHECK(fast.overshoot_pct == doctest::Approx(23.0).epsilon(0.02));
}

TEST_CASE("2dof form: the designed response without the kick, under 1 % overshoot") {
  const std::array<double, 4> model = {-1.806, 0.8056, 0.04475, 0.043};
  for (double wn : {2.0, 4.0, 8.0}) {
    for (double zeta : {0.9, 1.0}) {
      const auto r = fixed_design_step(model, zeta, wn, ControllerForm::two_dof, 10.0);
      INFO("zeta " << zeta << " wn " << wn);
      CHECK(r.overshoot_pct < 1.0);
      CHECK(std::abs(r.final_error) < 1e-3);
    }
  }
  // Critically damped wn = 2: the 2 % settling time of the continuous design, 5.83 / wn.
  const auto r = fixed_design_step(model, 1.0, 2.0, ControllerForm::two_dof, 10.0);
  CHECK(r.settling_s == doctest::Approx(5.8335 / 2.0).epsilon(0.03));
}

namespace {

/// The 2dof loop, fixed at the exact model of an ARX plant (identification off), and
/// that plant as its difference equation; a 1 rad step at n = 10, never saturated. Returns the largest gap between
/// y and the designed response t0 B/D r computed on its own (the observer poles must cancel).
template <int N>
double observer_step_gap(const std::array<double, N>& a, const std::array<double, N>& b, double p) {
  LoopSettings settings;
  settings.sample_time = 0.05;
  settings.estimator.order = N;
  settings.mode = Mode::adaptive;
  settings.voltage_limit = 1000.0;  // the largest allowed; the step stays far below it
  for (int k = 0; k < N; ++k) {
    settings.estimator.theta0[k] = a[k];
    settings.estimator.theta0[N + k] = b[k];
  }
  settings.pole_placement.zeta = 0.8;
  settings.pole_placement.wn = 3.0;
  settings.pole_placement.form = ControllerForm::two_dof;
  settings.pole_placement.observer_pole = p;
  const auto invalid = settings.validate();
  REQUIRE_MESSAGE(!invalid, (invalid ? invalid->message : ""));
  SelfTuningLoop<N> loop(settings);
  const auto d = desired_polynomial(0.8, 3.0, 0.05);
  double b_sum = 0.0;
  for (double bi : b) b_sum += bi;
  const double t0 = (1.0 + d[0] + d[1]) / b_sum;
  std::array<double, N> y_past{}, u_past{}, r_past{};
  std::array<double, 2> ref_past{};
  double gap = 0.0, y = 0.0;
  for (int n = 0; n < 200; ++n) {
    if (n == 10) {
      LoopCommand step{loop.settings()};
      step.settings.setpoint = 1.0;
      REQUIRE(loop.apply(step));
    }
    const Sample s = loop.step(y);
    REQUIRE(s.active == ActiveController::adaptive);
    REQUIRE_FALSE(s.saturated);
    // y(n) of the designed response: D y = t0 B r.
    double ref = -d[0] * ref_past[0] - d[1] * ref_past[1];
    for (int k = 0; k < N; ++k) ref += t0 * b[k] * r_past[k];
    gap = std::max(gap, std::abs(y - ref));
    ref_past = {ref, ref_past[0]};
    // The plant's next output.
    for (int k = N - 1; k > 0; --k) {
      u_past[k] = u_past[k - 1];
      r_past[k] = r_past[k - 1];
    }
    u_past[0] = s.u;
    r_past[0] = s.r;
    double next = 0.0;
    for (int k = 0; k < N; ++k) next += -a[k] * (k == 0 ? y : y_past[k - 1]) + b[k] * u_past[k];
    for (int k = N - 1; k > 0; --k) y_past[k] = y_past[k - 1];
    y_past[0] = y;
    y = next;
  }
  CHECK(std::abs(y - 1.0) < 1e-6);  // at rest on the setpoint
  return gap;
}

}  // namespace

TEST_CASE("observer poles: the 2dof step is still the designed response t0 B/D, orders 2 and 3") {
  const DiscreteModel m2 = zoh_transfer_function(MotorParams{}, 0.05);
  MotorParams slow_coil;
  slow_coil.La = 0.05;
  const DiscreteModel m3 = zoh_transfer_function(slow_coil, 0.05);
  for (double p : {0.0, 0.3, 0.5, 0.8}) {
    CAPTURE(p);
    CHECK(observer_step_gap<2>({m2.den[1], m2.den[2]}, {m2.num[1], m2.num[2]}, p) < 1e-9);
    // At 0.8 this order-3 design's F has its roots at |z| = 1.09: refused (the supervisor's check).
    if (p < 0.8) {
      CHECK(observer_step_gap<3>({m3.den[1], m3.den[2], m3.den[3]}, {m3.num[1], m3.num[2], m3.num[3]}, p) < 1e-9);
    }
  }
}

TEST_CASE("saturation with anti-windup: a step far beyond the limit does not wind up") {
  const std::array<double, 4> model = {-1.806, 0.8056, 0.04475, 0.043};
  // 1 rad with wn = 4 asks for about 30 V; the limit is 2 V.
  const auto limited = fixed_design_step(model, 1.0, 4.0, ControllerForm::paper, 2.0, 20.0);
  CHECK(limited.max_abs_u <= 2.0);
  CHECK(std::abs(limited.final_error) < 1e-3);
  // Without anti-windup the integrator would charge during the long saturation and overshoot
  // far more than the unsaturated loop (23 %); with it the overshoot stays below that.
  CHECK(limited.overshoot_pct < 23.0);
}

TEST_CASE("load torque: the pole-placement PID removes the steady-state error") {
  const std::array<double, 4> model = {-1.80563538, 0.80563538, 0.0447535, 0.0430363};
  const auto r = fixed_design_step(model, 0.9, 4.0, ControllerForm::paper, 10.0, 20.0, 0.01);
  CHECK(std::abs(r.final_error) < 1e-6);
}

TEST_CASE("bumpless hand-over from PD to adaptive and back") {
  LoopSettings settings;
  settings.setpoint = 1.0;
  settings.estimator.theta0 = {-1.80563538, 0.80563538, 0.0447535, 0.0430363};
  SimPlantSettings plant;
  plant.load_torque = 0.005;  // so the PD holds a nonzero voltage at the hand-over
  SelfTuningLoop<2> loop(settings);
  SimMotor sim(plant, 0.05);
  Sample s;
  for (int n = 0; n < 200; ++n) {
    s = loop.step(sim.read());
    sim.write(s.u);
  }
  const double u_before = s.u;
  CHECK(std::abs(u_before) > 0.01);
  LoopCommand command{loop.settings()};
  command.settings.mode = Mode::adaptive;
  loop.apply(command);
  s = loop.step(sim.read());
  sim.write(s.u);
  CHECK(s.active == ActiveController::adaptive);
  CHECK(std::abs(s.u - u_before) < 0.02);  // a 10 V-scale controller, no jump
  for (int n = 0; n < 200; ++n) {
    s = loop.step(sim.read());
    sim.write(s.u);
  }
  const double u_adaptive = s.u;
  const double e_adaptive = s.r - s.y;
  command.settings.mode = Mode::pd;
  loop.apply(command);
  s = loop.step(sim.read());
  CHECK(s.active == ActiveController::pd);
  // PD has no integrator, so it cannot hold the load's voltage at zero error; tracking makes it
  // continue from the last output through its derivative state, which decays with alpha.
  const double e = s.r - s.y;
  const double expected = 0.5 * e + 0.1 * (u_adaptive - 0.5 * e_adaptive) + 2.5 * (e - e_adaptive);
  CHECK(s.u == doctest::Approx(expected).epsilon(1e-9));
}

TEST_CASE("auto mode: PD until identification converges, then adaptive; PD again on reset") {
  LoopSettings settings;
  settings.setpoint = 1.0;
  settings.mode = Mode::automatic;
  SelfTuningLoop<2> loop(settings);
  SimMotor sim(SimPlantSettings{}, 0.05);
  int first_adaptive = -1;
  for (int n = 0; n < 600; ++n) {
    if (n == 100) {
      LoopCommand command{loop.settings()};
      command.settings.identification = true;
      command.settings.prbs.enabled = true;
      loop.apply(command);
    }
    const Sample s = loop.step(sim.read());
    sim.write(s.u);
    if (n < 100) CHECK(s.active == ActiveController::pd);
    if (s.active == ActiveController::adaptive && first_adaptive < 0) first_adaptive = n;
  }
  REQUIRE(first_adaptive > 100);
  CHECK(first_adaptive < 300);  // within 10 s of identification start
  CHECK(loop.converged());
  LoopCommand reset{loop.settings()};
  reset.reset_estimator = true;
  loop.apply(reset);
  const Sample s = loop.step(sim.read());
  CHECK_FALSE(s.converged);
  CHECK(s.active == ActiveController::pd);
}

TEST_CASE("auto mode falls back to PD when the estimate has the wrong gain sign") {
  LoopSettings settings;
  settings.setpoint = 1.0;
  settings.mode = Mode::automatic;
  settings.supervisor.gain_sign = -1;  // the rig is wired the other way round, say
  SelfTuningLoop<2> loop(settings);
  SimMotor sim(SimPlantSettings{}, 0.05);
  LoopCommand command{loop.settings()};
  command.settings.identification = true;
  command.settings.prbs.enabled = true;
  loop.apply(command);
  for (int n = 0; n < 600; ++n) {
    const Sample s = loop.step(sim.read());
    sim.write(s.u);
    CHECK_FALSE(s.estimate_valid);
    REQUIRE(s.active == ActiveController::pd);
  }
}

TEST_CASE("adaptive mode keeps the last good controller when the estimate turns ill-conditioned") {
  LoopSettings settings;
  settings.mode = Mode::adaptive;
  settings.setpoint = 1.0;
  settings.estimator.theta0 = {-1.8, 0.8, 0.05, -0.04};  // zero at 0.8 cancels the pole at 0.8
  SelfTuningLoop<2> loop(settings);
  const Sample first = loop.step(0.0);
  CHECK_FALSE(first.estimate_valid);
  CHECK(first.active == ActiveController::pd);  // no design yet: PD holds the loop
  LoopCommand good{loop.settings()};
  good.settings.estimator.theta0 = {-1.806, 0.8056, 0.04475, 0.043};
  good.reset_estimator = true;
  loop.apply(good);
  const Sample designed = loop.step(0.0);
  CHECK(designed.active == ActiveController::adaptive);
  const double beta0 = designed.beta[0];
  LoopCommand bad{loop.settings()};
  bad.settings.estimator.theta0 = {-1.8, 0.8, 0.05, -0.04};
  bad.reset_estimator = true;
  loop.apply(bad);
  const Sample kept = loop.step(0.0);
  CHECK_FALSE(kept.estimate_valid);
  CHECK(kept.active == ActiveController::adaptive);
  CHECK(kept.beta[0] == beta0);
}

TEST_CASE("a non-finite measurement never reaches the motor") {
  LoopSettings settings;
  settings.setpoint = 1.0;
  settings.identification = true;
  SelfTuningLoop<2> loop(settings);
  loop.step(0.0);
  const Sample s = loop.step(std::nan(""));
  CHECK(s.u == 0.0);
  CHECK(s.ident == IdentState::off);
  CHECK(std::isfinite(s.p_trace));
  const Sample next = loop.step(0.1);
  CHECK(std::isfinite(next.u));
  CHECK(next.theta[0] == next.theta[0]);
}

TEST_CASE("off mode holds 0 V, PRBS included") {
  LoopSettings settings;
  settings.mode = Mode::off;
  settings.setpoint = 1.0;
  settings.prbs.enabled = true;
  SelfTuningLoop<2> loop(settings);
  for (int n = 0; n < 10; ++n) CHECK(loop.step(0.0).u == 0.0);
}

TEST_CASE("commands that change the order or the sample time are refused whole") {
  LoopSettings settings;
  SelfTuningLoop<2> loop(settings);
  LoopCommand command{settings};
  command.settings.sample_time = 0.01;
  command.settings.setpoint = 3.0;
  CHECK_FALSE(loop.apply(command));
  CHECK(loop.settings().setpoint == 0.0);
  command.settings = settings;
  command.settings.estimator.order = 3;
  CHECK_FALSE(loop.apply(command));
}

TEST_CASE("order-3 loop identifies the full ZOH model of a motor with a slow electrical pole") {
  MotorParams motor;
  motor.La = 0.05;  // electrical time constant 37 ms, visible at Ts = 0.01
  const double Ts = 0.01;
  LoopSettings settings;
  settings.sample_time = Ts;
  settings.estimator.order = 3;
  settings.estimator.erls.lambda = 0.99;
  settings.setpoint = 1.0;
  settings.identification = true;
  settings.prbs.enabled = true;
  SelfTuningLoop<3> loop(settings);
  SimPlantSettings plant;
  plant.motor = motor;
  SimMotor sim(plant, Ts);
  Sample s;
  for (int n = 0; n < 3000; ++n) {
    s = loop.step(sim.read());
    sim.write(s.u);
  }
  const DiscreteModel m = zoh_transfer_function(motor, Ts);
  for (int k = 0; k < 3; ++k) {
    CHECK(s.theta[k] == doctest::Approx(m.den[k + 1]).epsilon(1e-6).scale(1.0));
    CHECK(s.theta[3 + k] == doctest::Approx(m.num[k + 1]).epsilon(1e-6).scale(m.num[1]));
  }
}

namespace {

/// How the test tells the loop what the actuator applied.
enum class AppliedReport {
  measured,        ///< the driver knows (the simulator's saturation): record_applied(v, true)
  unknown,         ///< a driver that does not: nothing recorded, the loop's own command stands
  command_trusted  ///< the command claimed as applied, saturation or not: identification before it knew
};

struct SaturatedIdentification {
  double relative_error = 0.0;  ///< the largest |theta_i - true_i| / max |true part|
  int saturated_samples = 0;    ///< samples held out of the update (IdentState::saturated)
  int updates = 0;
};

/// PD steps of +-6 rad with the PRBS and identification on, the loop limited to `loop_limit`,
/// the amplifier to `actuator_limit`.
SaturatedIdentification identify_through_saturation(double loop_limit, double actuator_limit, AppliedReport report) {
  LoopSettings settings;
  settings.voltage_limit = loop_limit;
  settings.identification = true;
  settings.prbs.enabled = true;
  settings.prbs.config.amplitude = 0.2;
  SimPlantSettings plant;
  plant.voltage_limit = actuator_limit;
  SelfTuningLoop<2> loop(settings);
  SimMotor sim(plant, settings.sample_time);
  SaturatedIdentification out;
  for (int n = 0; n < 1200; ++n) {
    if (n % 100 == 0) {
      LoopCommand command{loop.settings()};
      command.settings.setpoint = (n / 100) % 2 == 0 ? 6.0 : -6.0;
      REQUIRE(loop.apply(command));
    }
    const Sample s = loop.step(sim.read());
    sim.write(s.u);
    if (report == AppliedReport::measured) loop.record_applied(sim.saturated_input(s.u), true);
    if (report == AppliedReport::command_trusted) loop.record_applied(s.u, true);
    out.saturated_samples += s.ident == IdentState::saturated;
    out.updates += s.ident == IdentState::updating;
  }
  const DiscreteModel truth = zoh_transfer_function(plant.motor, settings.sample_time);
  const std::array<double, 4> exact = {truth.den[1], truth.den[2], truth.num[1], truth.num[2]};
  const auto& theta = loop.estimator().theta();
  const double a_scale = std::max(std::abs(exact[0]), std::abs(exact[1]));
  const double b_scale = std::max(std::abs(exact[2]), std::abs(exact[3]));
  for (int k = 0; k < 4; ++k) {
    out.relative_error = std::max(out.relative_error, std::abs(theta(k) - exact[k]) / (k < 2 ? a_scale : b_scale));
  }
  return out;
}

}  // namespace

TEST_CASE("identification from the voltage applied: an amplifier saturating below the loop's limit biases nothing") {
  // The loop may command 10 V, the amplifier gives 2 V: every step commands far more than it gets.
  const auto measured = identify_through_saturation(10.0, 2.0, AppliedReport::measured);
  const auto trusted = identify_through_saturation(10.0, 2.0, AppliedReport::command_trusted);
  MESSAGE("amplifier at 2 V, loop at 10 V: relative error " << measured.relative_error << " from the applied voltage, "
                                                            << trusted.relative_error << " from the command");
  CHECK(measured.relative_error < 0.01);
  CHECK(trusted.relative_error > 0.3);  // the bias the issue measured (77-85 %): what the applied voltage removes
  CHECK(measured.saturated_samples == 0);  // a known voltage is learnt from, at the limit too

  // A driver that cannot say: samples at the loop's limit are left out. Loop at 2.2 V, amplifier
  // at 2 V: the saturated samples, which carry the wrong voltage, no longer bias the estimate.
  const auto unknown = identify_through_saturation(2.2, 2.0, AppliedReport::unknown);
  const auto unknown_trusted = identify_through_saturation(2.2, 2.0, AppliedReport::command_trusted);
  MESSAGE("amplifier at 2 V, loop at 2.2 V, applied voltage unknown: relative error " << unknown.relative_error
          << " with " << unknown.saturated_samples << " of " << unknown.saturated_samples + unknown.updates
          << " samples left out, " << unknown_trusted.relative_error << " learning from them");
  CHECK(unknown.saturated_samples > 50);
  CHECK(unknown.relative_error < 0.05);
  CHECK(unknown_trusted.relative_error > 3.0 * unknown.relative_error);
  // With the loop's limit the amplifier's, nothing is wrong at the limit, and samples there are
  // only left out when the driver cannot confirm it.
  const auto matched = identify_through_saturation(2.0, 2.0, AppliedReport::unknown);
  CHECK(matched.saturated_samples > 50);
  CHECK(matched.relative_error < 0.01);
}

TEST_CASE("a control near the limit withholds the PRBS and keeps the whole limit, and the sample says so") {
  LoopSettings settings;
  settings.voltage_limit = 2.0;
  settings.identification = true;
  settings.prbs.enabled = true;
  settings.prbs.config.amplitude = 0.3;
  settings.setpoint = 40.0;  // the PD saturates for a while, then comes off the limit
  SelfTuningLoop<2> loop(settings);
  SimMotor sim(SimPlantSettings{}, settings.sample_time);
  int withheld = 0, with_prbs = 0, saturated = 0;
  for (int n = 0; n < 100; ++n) {
    const Sample s = loop.step(sim.read());
    sim.write(s.u);
    loop.record_applied(sim.saturated_input(s.u), true);
    CHECK(std::abs(s.u) <= settings.voltage_limit);
    const double control = s.u_c + s.u_friction;
    CHECK(s.prbs_withheld == (std::abs(control) + 0.3 > 2.0));
    if (s.prbs_withheld) {
      ++withheld;
      CHECK(s.prbs == 0.0);  // logged as applied: none
      CHECK(s.u == std::clamp(control, -2.0, 2.0));  // the control alone, up to the whole limit
    } else {
      ++with_prbs;
      CHECK(std::abs(s.prbs) == 0.3);
      CHECK(s.u == control + s.prbs);  // the PRBS whole
    }
    saturated += s.saturated;
  }
  MESSAGE(withheld << " samples with the PRBS withheld, " << with_prbs << " with it, " << saturated << " saturated");
  CHECK(withheld > 20);
  CHECK(with_prbs > 20);
  CHECK(saturated <= withheld);  // the PRBS never pushes the output into the limit
}
