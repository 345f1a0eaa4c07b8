#pragma once
// Pseudo-random binary sequence from a maximal-length Fibonacci LFSR (docs/algorithms.md section 4).

#include <cstdint>
#include <optional>
#include <string>

#include "core/validation.hpp"

namespace selftune {

struct PrbsConfig {
  int bits = 5;               ///< register length, 2..16; period 2^bits - 1 bits
  double amplitude = 0.3;     ///< V; the output is +amplitude for a 1 bit, -amplitude for 0
  std::uint32_t seed = 0;     ///< initial register state, < 2^bits; 0 means all ones (the paper's 0b11111)
  int divider = 1;            ///< a new bit every `divider` samples, 1..1000

  /// A seed of 0 is taken as all ones, so the default works for every length.
  [[nodiscard]] std::uint32_t effective_seed() const {
    return seed == 0 ? (1u << bits) - 1u : seed;
  }
  [[nodiscard]] std::optional<ValidationError> validate(const std::string& prefix = "prbs.") const;
};

/// Feedback taps (bit positions XORed and shifted into the top bit) that give a
/// maximal-length sequence; for 5 bits bit0 xor bit2, the polynomial x^5 + x^3 + 1.
std::uint32_t prbs_tap_mask(int bits);

/// Stepped PRBS generator. Real-time safe.
class Prbs {
 public:
  explicit Prbs(const PrbsConfig& config = {}) { configure(config); }

  /// Takes new settings and restarts the sequence from the seed.
  void configure(const PrbsConfig& config);
  /// Changes the amplitude without restarting the sequence.
  void set_amplitude(double amplitude) { config_.amplitude = amplitude; }
  /// Restarts the sequence from the seed: the next value is the first bit again.
  void restart();

  /// The value for this sample (V), then advances. Real-time safe.
  double next();
  /// The bit the next call to next() will use.
  [[nodiscard]] bool current_bit() const { return (state_ & 1u) != 0; }
  [[nodiscard]] const PrbsConfig& config() const { return config_; }
  [[nodiscard]] std::uint32_t period_bits() const { return (1u << config_.bits) - 1u; }

 private:
  PrbsConfig config_;
  std::uint32_t mask_ = 0;
  std::uint32_t state_ = 0;
  int held_ = 0;  ///< samples the current bit has been held for (clock divider)
};

}  // namespace selftune
