#include <doctest/doctest.h>

#include <cmath>

#include "drivers/sim/sim_driver.hpp"
#include "drivers/sim/sim_motor.hpp"

using namespace selftune;

TEST_CASE("the simulator follows the exact ZOH transfer function, not the ARX model") {
  // Drive with a PRBS-like input and compare with the difference equation of the exact model.
  const double Ts = 0.05;
  SimMotor sim(SimPlantSettings{}, Ts);
  const DiscreteModel m = zoh_transfer_function(MotorParams{}, Ts);
  std::array<double, 3> y_past{}, u_past{};
  for (int n = 0; n < 400; ++n) {
    double y_tf = 0;
    for (int k = 0; k < 3; ++k) y_tf += -m.den[k + 1] * y_past[k] + m.num[k + 1] * u_past[k];
    const double y = sim.read();
    REQUIRE(y == doctest::Approx(y_tf).epsilon(1e-10).scale(1.0));
    const double u = ((n * 7) % 11 < 5) ? 1.0 : -0.5;
    sim.write(u);
    for (int k = 2; k > 0; --k) {
      y_past[k] = y_past[k - 1];
      u_past[k] = u_past[k - 1];
    }
    y_past[0] = y;
    u_past[0] = u;
  }
}

TEST_CASE("steady-state speed under a constant voltage: Km u / (Kb Km + Ra Bm)") {
  const MotorParams p;
  SimMotor sim(SimPlantSettings{}, 0.01);
  for (int n = 0; n < 500; ++n) sim.write(1.0);
  CHECK(sim.speed() == doctest::Approx(p.Km / (p.Kb * p.Km + p.Ra * p.Bm)).epsilon(1e-9));
}

TEST_CASE("load torque: stall current TL / Km and the speed it costs") {
  const MotorParams p;
  SimPlantSettings plant;
  plant.load_torque = 0.02;
  SimMotor sim(plant, 0.01);
  for (int n = 0; n < 500; ++n) sim.write(0.0);
  // Driven backwards by the load: speed = -Ra TL / (Kb Km + Ra Bm).
  CHECK(sim.speed() == doctest::Approx(-p.Ra * plant.load_torque / (p.Kb * p.Km + p.Ra * p.Bm)).epsilon(1e-9));
}

TEST_CASE("voltage limit, quantization and seeded noise") {
  SimPlantSettings plant;
  plant.voltage_limit = 1.0;
  SimMotor limited(plant, 0.01);
  SimMotor reference(SimPlantSettings{}, 0.01);
  for (int n = 0; n < 100; ++n) {
    limited.write(5.0);
    reference.write(1.0);
  }
  CHECK(limited.angle() == doctest::Approx(reference.angle()).epsilon(1e-14));
  limited.write(std::nan(""));  // a NaN command is treated as 0 V
  CHECK(std::isfinite(limited.angle()));

  plant = SimPlantSettings{};
  plant.initial_angle = 0.123456;
  plant.quantization = 0.001;
  SimMotor quantized(plant, 0.05);
  CHECK(quantized.read() == doctest::Approx(0.123).epsilon(1e-12));

  plant = SimPlantSettings{};
  plant.noise_std = 0.01;
  plant.seed = 42;
  SimMotor a(plant, 0.05), b(plant, 0.05);
  double sum = 0, sum2 = 0;
  const int count = 20000;
  for (int n = 0; n < count; ++n) {
    const double ya = a.read(), yb = b.read();
    REQUIRE(ya == yb);  // same seed, same sequence
    sum += ya;
    sum2 += ya * ya;
  }
  CHECK(std::abs(sum / count) < 4 * 0.01 / std::sqrt(count));
  CHECK(std::sqrt(sum2 / count) == doctest::Approx(0.01).epsilon(0.03));
}

TEST_CASE("runtime parameter change keeps the state and changes the dynamics") {
  SimMotor sim(SimPlantSettings{}, 0.05);
  for (int n = 0; n < 10; ++n) sim.write(1.0);
  const double angle = sim.angle(), speed = sim.speed();
  SimPlantSettings heavier = sim.settings();
  heavier.motor.Jm *= 2;
  sim.set_parameters(heavier);
  CHECK(sim.angle() == angle);
  CHECK(sim.speed() == speed);
  const DiscreteModel m = sim.true_model();
  CHECK(m.discrete_poles[1].real() == doctest::Approx(zoh_transfer_function(heavier.motor, 0.05).discrete_poles[1].real()));
  CHECK(m.discrete_poles[1].real() > zoh_transfer_function(MotorParams{}, 0.05).discrete_poles[1].real());
}

TEST_CASE("plant validation names the field") {
  SimPlantSettings p;
  p.noise_std = -1;
  CHECK(p.validate()->field == "plant.noise_std");
  p = SimPlantSettings{};
  p.voltage_limit = 0;
  CHECK(p.validate()->field == "plant.voltage_limit");
  p = SimPlantSettings{};
  p.motor.Km = 0;
  CHECK(p.validate()->field == "plant.motor.Km");
  p = SimPlantSettings{};
  p.load_torque = INFINITY;
  CHECK(p.validate()->field == "plant.load_torque");
}

TEST_CASE("the input the amplifier's saturation lets through moves the motor exactly as the command does") {
  // saturated_input(u) is what the simulator reports as applied (Driver::applied_voltage): the
  // loop identifies from it, so it must be the command's equivalent, dead zone and limit included.
  SimPlantSettings plant;
  plant.voltage_limit = 1.5;
  plant.dead_zone = 0.4;
  SimMotor commanded(plant, 0.01), reported(plant, 0.01);
  for (int n = 0; n < 300; ++n) {
    const double u = 6.0 * std::sin(0.05 * n) * std::cos(0.013 * n);
    const double applied = commanded.saturated_input(u);
    CHECK(std::abs(applied) <= 1.9 + 1e-15);
    if (std::abs(u) <= 1.9) CHECK(applied == u);
    commanded.write(u);
    reported.write(applied);
    REQUIRE(reported.angle() == commanded.angle());
  }
  CHECK(commanded.saturated_input(NAN) == 0.0);
  SimDriver driver(plant, 0.01);
  driver.activate();
  (void)driver.read();
  CHECK(driver.write(5.0) == IoStatus::ok);
  CHECK(driver.applied_voltage() == 1.9);
  driver.deactivate();
  CHECK(driver.applied_voltage() == 0.0);
}
