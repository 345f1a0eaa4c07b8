// Proves that a sample step allocates nothing: Eigen's runtime malloc check plus a counting
// global operator new for everything else.
#define EIGEN_RUNTIME_NO_MALLOC
// Release builds define EIGEN_NO_DEBUG, which would turn Eigen's malloc check (an eigen_assert)
// off: this file needs it on.
#undef EIGEN_NO_DEBUG
#undef NDEBUG  // eigen_assert is assert(): Release's -DNDEBUG would compile it out
#include <doctest/doctest.h>

#include <atomic>
#include <cmath>
#include <cstdlib>
#include <new>

#include "core/loop.hpp"
#include "core/safety_monitor.hpp"
#include "drivers/sim/sim_motor.hpp"

#include "tests/allocation_counter.hpp"

using namespace selftune;
using selftune::testing::g_allocations;

namespace {

/// Counts allocations, and makes Eigen assert on any of its own.
class NoAllocationScope {
 public:
  NoAllocationScope() { Eigen::internal::set_is_malloc_allowed(false); }
  ~NoAllocationScope() { Eigen::internal::set_is_malloc_allowed(true); }

 private:
  selftune::testing::CountAllocations count_;
};

template <typename Loop>
long run_all_modes(Loop& loop, SimMotor& sim, double Ts) {
  // Every command is built before the scope: building it is the HTTP thread's job.
  std::vector<LoopCommand> commands;
  LoopSettings s = loop.settings();
  s.setpoint = 1.0;
  s.identification = true;
  s.prbs.enabled = true;
  commands.push_back({s});
  s.mode = Mode::automatic;
  commands.push_back({s});
  s.mode = Mode::adaptive;
  s.pole_placement.form = ControllerForm::two_dof;
  commands.push_back({s});
  s.prbs.enabled = false;
  s.estimator.erls.forgetting = Forgetting::directional;
  commands.push_back({s, true});
  s.mode = Mode::off;
  commands.push_back({s});
  (void)Ts;

  NoAllocationScope scope;
  for (const auto& command : commands) {
    loop.apply(command);
    for (int n = 0; n < 400; ++n) {
      const Sample sample = loop.step(sim.read());
      sim.write(sample.u);
    }
  }
  return g_allocations.load();
}

}  // namespace

TEST_CASE("order-2 loop and simulator steps allocate nothing") {
  LoopSettings settings;
  SelfTuningLoop<2> loop(settings);
  SimPlantSettings plant;
  plant.noise_std = 0.001;
  SimMotor sim(plant, settings.sample_time);
  CHECK(run_all_modes(loop, sim, settings.sample_time) == 0);
  // The check is live: an allocation inside the scope is counted.
  {
    static void* volatile sink;
    NoAllocationScope scope;
    sink = ::operator new(16);
    ::operator delete(sink);
    CHECK(g_allocations.load() == 1);
    CHECK_FALSE(Eigen::internal::is_malloc_allowed());  // and Eigen would assert on a heap matrix
  }
}

TEST_CASE("order-3 loop steps allocate nothing") {
  LoopSettings settings;
  settings.estimator.order = 3;
  SelfTuningLoop<3> loop(settings);
  SimMotor sim(SimPlantSettings{}, settings.sample_time);
  CHECK(run_all_modes(loop, sim, settings.sample_time) == 0);
}

TEST_CASE("the run-time-order wrapper allocates nothing either") {
  LoopSettings settings;
  AnyLoop loop(settings);
  SimMotor sim(SimPlantSettings{}, settings.sample_time);
  CHECK(run_all_modes(loop, sim, settings.sample_time) == 0);
}

TEST_CASE("the friction-aware model, its compensation and the hold near the setpoint allocate nothing (orders 2 and 3)") {
  LoopSettings settings;
  settings.estimator.friction_model = true;
  settings.pole_placement.hold_band = 0.01;
  settings.pole_placement.friction_compensation = true;
  {
    SelfTuningLoop<2> loop(settings);
    SimMotor sim(*sim_plant_preset("lab-servo"), settings.sample_time);
    CHECK(run_all_modes(loop, sim, settings.sample_time) == 0);
  }
  settings.estimator.offset_model = true;
  settings.estimator.order = 3;
  SelfTuningLoop<3> loop(settings);
  SimMotor sim(*sim_plant_preset("lab-servo"), settings.sample_time);
  CHECK(run_all_modes(loop, sim, settings.sample_time) == 0);
}

TEST_CASE("switching the friction model off and on at run time allocates nothing") {
  LoopSettings on;
  on.setpoint = 1.0;
  on.identification = true;
  on.prbs.enabled = true;
  on.estimator.friction_model = true;
  on.estimator.offset_model = true;
  LoopSettings off = on;
  off.estimator.friction_model = false;
  off.estimator.offset_model = false;
  AnyLoop loop(on);
  SimMotor sim(*sim_plant_preset("lab-servo"), on.sample_time);
  const LoopCommand to_off{off};
  const LoopCommand to_on{on};
  NoAllocationScope scope;
  for (int n = 0; n < 200; ++n) {
    if (n == 50) loop.apply(to_off);
    if (n == 100) loop.apply(to_on);
    sim.write(loop.step(sim.read()).u);
  }
  CHECK(g_allocations.load() == 0);
}

TEST_CASE("a runtime plant change in the simulator allocates nothing (it runs between samples of the RT thread)") {
  SimMotor sim(SimPlantSettings{}, 0.01);
  SimPlantSettings heavier = sim.settings();
  heavier.motor.Jm *= 2;
  heavier.load_torque = 0.01;
  NoAllocationScope scope;
  sim.set_parameters(heavier);
  sim.write(1.0);
  CHECK(g_allocations.load() == 0);
  CHECK(std::isfinite(sim.read()));
}

TEST_CASE("the rig plant (friction, backlash, substeps) and turning it on at run time allocate nothing") {
  LoopSettings settings;
  AnyLoop loop(settings);
  SimMotor sim(*sim_plant_preset("lab-servo"), settings.sample_time);
  CHECK(run_all_modes(loop, sim, settings.sample_time) == 0);
  SimMotor ideal(SimPlantSettings{}, 0.01);
  const SimPlantSettings rig = *sim_plant_preset("lab-servo");
  NoAllocationScope scope;
  ideal.set_parameters(rig);
  ideal.write(1.0);
  CHECK(g_allocations.load() == 0);
  CHECK(std::isfinite(ideal.read()));
}

TEST_CASE("the safety monitor's checks, trip and clear allocate nothing") {
  const SafetyConfig config{-1.0, 1.0, 20.0, 0.1, 0.05};
  SafetyMonitor monitor(0.01);
  NoAllocationScope scope;
  for (int n = 0; n < 1000; ++n) {
    monitor.check_reading(n % 100 == 99 ? NAN : 0.5 * std::sin(0.01 * n), config);
    Sample s;
    s.saturated = n % 7 != 0;
    s.plant_sign_contradicted = n % 211 == 0;
    s.r = 1.0;
    s.u = 10.0;
    monitor.check_output(s, config);
    if (n % 50 == 0) monitor.add_missed_periods(1);
    if (n % 100 == 50) monitor.trip(FaultReason::overrun);
    if (monitor.faulted()) monitor.clear();
  }
  CHECK(g_allocations.load() == 0);
}

TEST_CASE("the iv estimator, its deviations and the deviation criterion allocate nothing (orders 2 and 3)") {
  LoopSettings settings;
  settings.estimator.method = EstimatorMethod::iv;
  settings.supervisor.converge_max_std = 0.1;
  SimPlantSettings plant;
  plant.noise_std = 0.01;
  {
    SelfTuningLoop<2> loop(settings);
    SimMotor sim(plant, settings.sample_time);
    CHECK(run_all_modes(loop, sim, settings.sample_time) == 0);
  }
  settings.estimator.order = 3;
  SelfTuningLoop<3> loop(settings);
  SimMotor sim(plant, settings.sample_time);
  CHECK(run_all_modes(loop, sim, settings.sample_time) == 0);
}

TEST_CASE("a live switch from erls to iv, and a replay with iv, allocate nothing") {
  LoopSettings settings;
  settings.setpoint = 1.0;
  settings.identification = true;
  settings.prbs.enabled = true;
  AnyLoop loop(settings);
  SimMotor sim(SimPlantSettings{}, settings.sample_time);
  LoopSettings iv = settings;
  iv.estimator.method = EstimatorMethod::iv;
  const LoopCommand to_iv{iv};
  AnyLoop replaying(iv);
  NoAllocationScope scope;
  for (int n = 0; n < 400; ++n) {
    if (n == 200) loop.apply(to_iv);
    const Sample sample = loop.step(sim.read());
    sim.write(sample.u);
    replaying.replay(sample.y, sample.u, true, sample.r, sample.prbs);
  }
  CHECK(g_allocations.load() == 0);
}
