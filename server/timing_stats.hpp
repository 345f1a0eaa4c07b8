#pragma once
// Loop timing statistics for /metrics and /api/state: a fixed-bin histogram (1 us bins up to
// 50 ms) per quantity, so quantiles over the whole run cost constant memory.

#include <algorithm>
#include <array>
#include <cstdint>
#include <vector>

namespace selftune {

class LatencyHistogram {
 public:
  static constexpr std::int64_t kBinNs = 1000;
  static constexpr std::size_t kBins = 50000;

  LatencyHistogram() : bins_(kBins + 1, 0) {}

  void add(std::int64_t ns) {
    const std::int64_t clamped = std::max<std::int64_t>(ns, 0);
    const auto bin = static_cast<std::size_t>(std::min<std::int64_t>(clamped / kBinNs, kBins));
    ++bins_[bin];
    ++count_;
    sum_ns_ += static_cast<double>(clamped);
    max_ns_ = std::max(max_ns_, clamped);
  }

  /// Upper edge of the bin holding quantile q (0..1), seconds; the maximum for q = 1.
  [[nodiscard]] double quantile_s(double q) const {
    if (count_ == 0) return 0.0;
    if (q >= 1.0) return static_cast<double>(max_ns_) * 1e-9;
    const auto target = static_cast<std::uint64_t>(q * static_cast<double>(count_ - 1)) + 1;
    std::uint64_t seen = 0;
    for (std::size_t i = 0; i < bins_.size(); ++i) {
      seen += bins_[i];
      if (seen >= target) {
        const double edge = static_cast<double>((static_cast<std::int64_t>(i) + 1) * kBinNs) * 1e-9;
        return std::min(edge, static_cast<double>(max_ns_) * 1e-9);
      }
    }
    return static_cast<double>(max_ns_) * 1e-9;
  }

  [[nodiscard]] std::uint64_t count() const { return count_; }
  [[nodiscard]] double sum_s() const { return sum_ns_ * 1e-9; }
  [[nodiscard]] double max_s() const { return static_cast<double>(max_ns_) * 1e-9; }

 private:
  std::vector<std::uint64_t> bins_;
  std::uint64_t count_ = 0;
  double sum_ns_ = 0.0;
  std::int64_t max_ns_ = 0;
};

}  // namespace selftune
