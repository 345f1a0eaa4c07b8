#include <doctest/doctest.h>

#include <set>
#include <string>
#include <vector>

#include "core/prbs.hpp"

using namespace selftune;

TEST_CASE("5-bit PRBS: the first 31 bits of docs/algorithms.md section 4") {
  Prbs prbs;  // defaults: 5 bits, seed all ones, 0.3 V
  std::string bits;
  for (int i = 0; i < 31; ++i) {
    const double v = prbs.next();
    CHECK((v == 0.3 || v == -0.3));
    bits += v > 0 ? '1' : '0';
  }
  CHECK(bits == "1111100011011101010000100101100");
  // Period 31: the next 31 bits repeat.
  std::string again;
  for (int i = 0; i < 31; ++i) again += prbs.next() > 0 ? '1' : '0';
  CHECK(again == bits);
  CHECK(prbs.period_bits() == 31);
}

TEST_CASE("every length 2..16 is maximal: period 2^n - 1, every nonzero state, balanced") {
  for (int n = 2; n <= 16; ++n) {
    PrbsConfig config;
    config.bits = n;
    config.amplitude = 1.0;
    REQUIRE_FALSE(config.validate());
    Prbs prbs(config);
    const std::uint32_t period = (1u << n) - 1u;
    std::uint32_t ones = 0;
    std::string first;
    std::set<std::uint32_t> windows;  // the n-bit windows of a maximal sequence are all nonzero states
    std::uint32_t window = 0;
    std::vector<bool> seq;
    for (std::uint32_t i = 0; i < period; ++i) seq.push_back(prbs.next() > 0);
    for (std::uint32_t i = 0; i < period; ++i) {
      ones += seq[i] ? 1u : 0u;
      window = 0;
      for (int k = 0; k < n; ++k) window |= (seq[(i + k) % period] ? 1u : 0u) << k;
      windows.insert(window);
    }
    INFO("bits = " << n);
    CHECK(ones == (1u << (n - 1)));      // 2^(n-1) ones, 2^(n-1) - 1 zeros
    CHECK(windows.size() == period);     // so the period is exactly 2^n - 1, never shorter
    CHECK(windows.count(0u) == 0);
    // And it repeats after one period.
    for (std::uint32_t i = 0; i < period; ++i) REQUIRE((prbs.next() > 0) == seq[i]);
  }
}

TEST_CASE("clock divider holds each bit and restart replays the sequence") {
  PrbsConfig config;
  config.divider = 3;
  Prbs prbs(config);
  std::string bits;
  for (int i = 0; i < 15; ++i) bits += prbs.next() > 0 ? '1' : '0';
  CHECK(bits == "111111111111111");  // the first five bits are ones, each held 3 samples
  for (int i = 0; i < 3; ++i) CHECK(prbs.next() < 0);
  prbs.restart();
  CHECK(prbs.next() > 0);
}

TEST_CASE("seed and amplitude") {
  PrbsConfig config;
  config.seed = 0b00001;
  config.amplitude = 0.5;
  Prbs prbs(config);
  CHECK(prbs.next() == 0.5);   // LSB of 00001
  CHECK(prbs.next() == -0.5);
  prbs.set_amplitude(0.1);
  CHECK(std::abs(prbs.next()) == 0.1);
}

TEST_CASE("PRBS validation") {
  PrbsConfig c;
  c.bits = 1;
  CHECK(c.validate()->field == "prbs.bits");
  c.bits = 17;
  CHECK(c.validate()->field == "prbs.bits");
  c = PrbsConfig{};
  c.seed = 32;  // not < 2^5
  CHECK(c.validate()->field == "prbs.seed");
  c = PrbsConfig{};
  c.amplitude = -0.1;
  CHECK(c.validate()->field == "prbs.amplitude");
  c.amplitude = std::nan("");
  CHECK(c.validate()->field == "prbs.amplitude");
  c = PrbsConfig{};
  c.divider = 0;
  CHECK(c.validate()->field == "prbs.divider");
}
