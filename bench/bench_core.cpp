// Cost per sample of the core pieces and throughput of the headless runner.
// Prints JSON lines; bench/run.sh collects them. Median of repeated batches, since these
// machines are shared: compare ratios taken in one run, not absolute numbers across runs.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <functional>
#include <string>
#include <vector>

#include "core/loop.hpp"
#include "core/robustness.hpp"
#include "drivers/sim/sim_motor.hpp"
#include "server/experiment.hpp"
#include "server/runner.hpp"

using namespace selftune;
using Clock = std::chrono::steady_clock;

namespace {

volatile double g_sink = 0.0;  // keeps results observable so nothing is optimized away

/// Runs `batch` (which performs `per_batch` operations) `repeats` times; median ns per operation.
struct Timing {
  double median_ns, min_ns;
};

Timing measure(const std::function<void()>& batch, int per_batch, int repeats = 51) {
  batch();  // warm up caches and branch predictors
  std::vector<double> ns;
  for (int r = 0; r < repeats; ++r) {
    const auto start = Clock::now();
    batch();
    const auto stop = Clock::now();
    ns.push_back(std::chrono::duration<double, std::nano>(stop - start).count() / per_batch);
  }
  std::sort(ns.begin(), ns.end());
  return {ns[ns.size() / 2], ns.front()};
}

void report(const char* name, const Timing& t) {
  std::printf("{\"bench\": \"%s\", \"median_ns\": %.2f, \"min_ns\": %.2f}\n", name, t.median_ns, t.min_ns);
}

/// Measurements of the paper scenario with identification on all the time, recorded once so
/// the loop benchmarks see realistic, varying inputs without the simulator's cost.
std::vector<double> recorded_measurements(int count) {
  LoopSettings settings;
  settings.setpoint = 1.0;
  settings.identification = true;
  settings.prbs.enabled = true;
  settings.mode = Mode::automatic;
  SelfTuningLoop<2> loop(settings);
  SimPlantSettings plant;
  plant.noise_std = 1e-4;
  SimMotor sim(plant, 0.05);
  std::vector<double> ys;
  for (int n = 0; n < count; ++n) {
    const double y = sim.read();
    ys.push_back(y);
    sim.write(loop.step(y).u);
  }
  return ys;
}

}  // namespace

int main() {
  constexpr int kBatch = 2000;
  const std::vector<double> ys = recorded_measurements(kBatch);

  {  // ERLS update alone, order 2.
    std::vector<Eigen::Vector4d> phis;
    for (int n = 2; n < kBatch; ++n) phis.emplace_back(-ys[n - 1], -ys[n - 2], 0.3 * ((n * 7) % 3 - 1), 0.3 * ((n * 5) % 3 - 1));
    Erls<4> erls;
    report("erls_update_order2", measure([&] {
             erls.reset();
             for (std::size_t i = 0; i < phis.size(); ++i) erls.update(phis[i], ys[i + 2]);
             g_sink = erls.theta()(0);
           }, static_cast<int>(phis.size())));
  }
  {  // Pole-placement design alone, order 2 and 3.
    const auto d = desired_polynomial(0.9, 4.0, 0.05);
    std::vector<std::array<double, 4>> models;
    for (int n = 0; n < kBatch; ++n) models.push_back({-1.8 + 1e-4 * (n % 17), 0.8 - 1e-4 * (n % 13), 0.045 + 1e-5 * (n % 7), 0.043});
    report("design_order2", measure([&] {
             double acc = 0;
             for (const auto& m : models) acc += design_pole_placement<2>({m[0], m[1]}, {m[2], m[3]}, d, 1e-9).controller.beta[0];
             g_sink = acc;
           }, kBatch));
    report("design_order3", measure([&] {
             double acc = 0;
             for (const auto& m : models) {
               acc += design_pole_placement<3>({m[0], m[1], 1e-6}, {m[2], m[3], 5e-6}, d, 1e-9).controller.beta[0];
             }
             g_sink = acc;
           }, kBatch));
  }
  {  // One evaluation of a design's robustness to the estimate's uncertainty (67 frequencies).
    const auto d = desired_polynomial(0.9, 4.0, 0.05);
    const RobustnessGrid grid(0.9, 4.0, 0.05);
    Eigen::Vector4d theta(-1.8056, 0.8056, 0.04475, 0.04304);
    const Eigen::Matrix4d covariance = 1e-8 * (Eigen::Matrix4d::Identity() + Eigen::Matrix4d::Constant(0.5));
    const auto c2 = design_pole_placement<2>({theta(0), theta(1)}, {theta(2), theta(3)}, d, 1e-9).controller;
    report("robustness_order2", measure([&] {
             double acc = 0;
             for (int n = 0; n < kBatch; ++n) {
               theta(3) = 0.04304 + 1e-9 * n;  // not hoisted out of the loop
               acc += robustness_ratio<2>(c2, theta, covariance, 3.0, grid);
             }
             g_sink = acc;
           }, kBatch));
  }
  {  // The full self-tuning step: ERLS + design + supervisor + control law + PRBS.
    LoopSettings settings;
    settings.setpoint = 1.0;
    settings.identification = true;
    settings.prbs.enabled = true;
    settings.mode = Mode::adaptive;
    report("full_step_order2", measure([&] {
             SelfTuningLoop<2> loop(settings);
             double acc = 0;
             for (double y : ys) acc += loop.step(y).u;
             g_sink = acc;
           }, kBatch));
    settings.estimator.order = 3;
    report("full_step_order3", measure([&] {
             SelfTuningLoop<3> loop(settings);
             double acc = 0;
             for (double y : ys) acc += loop.step(y).u;
             g_sink = acc;
           }, kBatch));
  }
  {  // The simulator: one read and one write.
    SimPlantSettings plant;
    plant.noise_std = 1e-3;
    SimMotor sim(plant, 0.05);
    report("simulator_sample", measure([&] {
             for (int n = 0; n < kBatch; ++n) sim.write(0.01 * (n % 5) - sim.read());
             g_sink = sim.angle();
           }, kBatch));
  }
  {  // The headless runner: an hour of simulated time at 1 kHz (3.6 M samples), no CSV.
    nlohmann::json doc = {{"sample_time", 0.001}, {"duration", 3600}, {"mode", "auto"},
                          {"pole_placement", {{"zeta", 0.9}, {"wn", 4.0}, {"form", "2dof"}}},
                          {"plant", {{"noise_std", 1e-4}}},
                          {"events", {{{"t", 0}, {"setpoint", 1.0}}, {{"t", 1}, {"identification", true}, {"prbs", {{"enabled", true}}}},
                                      {{"t", 30}, {"prbs", {{"enabled", false}}}}}}};
    const Experiment ex = parse_experiment(doc);
    std::vector<double> rates;
    for (int r = 0; r < 5; ++r) {
      const auto start = Clock::now();
      const RunSummary summary = run_experiment(ex);
      const double seconds = std::chrono::duration<double>(Clock::now() - start).count();
      rates.push_back(static_cast<double>(summary.samples) / seconds);
    }
    std::sort(rates.begin(), rates.end());
    std::printf("{\"bench\": \"runner_samples_per_second\", \"median\": %.0f, \"max\": %.0f}\n", rates[2], rates.back());
  }
  return 0;
}
