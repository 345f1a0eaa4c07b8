#include "server/batch_plant.hpp"

#include <cstring>

#include "drivers/external/external_driver.hpp"
#include "drivers/sim/sim_motor.hpp"

namespace selftune {

namespace {

class SimulatedPlant final : public BatchPlant {
 public:
  SimulatedPlant(const SimPlantSettings& plant, double Ts) : motor_(plant, Ts) {}
  Reading measure() override { return {IoStatus::ok, motor_.read()}; }
  IoStatus advance(double u) override {
    motor_.write(u);
    applied_ = motor_.saturated_input(u);
    return IoStatus::ok;
  }
  [[nodiscard]] std::optional<double> applied_voltage() const override { return applied_; }
  void set_parameters(const SimPlantSettings& plant) override { motor_.set_parameters(plant); }
  [[nodiscard]] std::optional<DiscreteModel> true_model() const override { return motor_.true_model(); }
  [[nodiscard]] std::optional<double> true_angle() const override { return motor_.output_angle(); }

 private:
  SimMotor motor_;
  double applied_ = 0.0;
};

/// The child answers each u with its next y, so advance() sends u and measure() waits for y.
class ExternalPlant final : public BatchPlant {
 public:
  ExternalPlant(const ExternalPlantConfig& config, double Ts, const std::atomic<int>* stop_signal)
      : driver_(config, Ts, ExternalTiming::lockstep) {
    driver_.set_interrupt_flag(stop_signal);
    driver_.configure();
    driver_.activate();
  }
  Reading measure() override { return driver_.read(); }
  IoStatus advance(double u) override { return driver_.write(u); }
  std::string finish() override {
    std::string fault = driver_.last_fault();
    driver_.deactivate();
    if (fault.empty()) return fault;
    if (const char* name = strerrorname_np(driver_.last_error()); name != nullptr && driver_.last_error() != 0) {
      fault += std::string(" [") + name + "]";
    }
    if (const std::string how = driver_.exit_description(); !how.empty()) fault += "; it " + how;
    return fault;
  }

 private:
  ExternalDriver driver_;
};

}  // namespace

std::unique_ptr<BatchPlant> make_batch_plant(const Experiment& experiment, const std::atomic<int>* stop_signal) {
  const double Ts = experiment.settings.sample_time;
  if (experiment.external) return std::make_unique<ExternalPlant>(*experiment.external, Ts, stop_signal);
  return std::make_unique<SimulatedPlant>(experiment.plant, Ts);
}

}  // namespace selftune
