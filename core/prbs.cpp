#include "core/prbs.hpp"

#include <bit>

namespace selftune {

std::uint32_t prbs_tap_mask(int bits) {
  // Lowest-weight masks (2 taps where a maximal trinomial exists, else 4) found by exhaustive
  // search of the period; tests/core/test_prbs.cpp checks the period and balance of each.
  static constexpr std::uint32_t kMasks[17] = {0,    0,    0x3,  0x3,  0x3,  0x5,  0x3,  0x3,  0x1d,
                                               0x11, 0x9,  0x5,  0x53, 0x1b, 0x2b, 0x3,  0x2d};
  return (bits >= 2 && bits <= 16) ? kMasks[bits] : 0;
}

std::optional<ValidationError> PrbsConfig::validate(const std::string& prefix) const {
  if (bits < 2 || bits > 16) {
    return ValidationError{prefix + "bits", prefix + "bits " + std::to_string(bits) + " must be in [2, 16]"};
  }
  if (auto error = detail::check_range(prefix + "amplitude", amplitude, 0.0, 1e3, true, true)) return error;
  if (seed >= (1u << bits)) {
    return ValidationError{prefix + "seed", prefix + "seed " + std::to_string(seed) + " must be < 2^bits = " +
                                                std::to_string(1u << bits)};
  }
  if (divider < 1 || divider > 1000) {
    return ValidationError{prefix + "divider", prefix + "divider " + std::to_string(divider) + " must be in [1, 1000]"};
  }
  return std::nullopt;
}

void Prbs::configure(const PrbsConfig& config) {
  config_ = config;
  mask_ = prbs_tap_mask(config.bits);
  restart();
}

void Prbs::restart() {
  state_ = config_.effective_seed();
  held_ = 0;
}

double Prbs::next() {
  const double value = current_bit() ? config_.amplitude : -config_.amplitude;
  if (++held_ >= config_.divider) {
    held_ = 0;
    const std::uint32_t feedback = static_cast<std::uint32_t>(std::popcount(state_ & mask_)) & 1u;
    state_ = (state_ >> 1) | (feedback << (config_.bits - 1));
  }
  return value;
}

}  // namespace selftune
