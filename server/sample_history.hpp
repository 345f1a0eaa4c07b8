#pragma once
// The stream's memory: the last minutes of samples, so that a dashboard that connects (a
// reload, a second tab, a tab opened late) draws what the others draw, not an empty plot.
//
// Two levels, as the dashboard keeps them: `raw`, the newest samples as they came (at least
// raw_capacity of them: ten minutes at 20 Hz, twelve seconds at 1 kHz), and `coarse`, the
// first and last extreme (min and max, in the order they came) of every bucket_s of loop time
// over span_s, whatever the loop rate. Both are stored in blocks of chunk_rows rows; a full
// block is serialized once, as one `history` event, and shared by every client that connects
// later, so a connection costs the serialization of the two partial blocks at most.
//
// Fed by the publisher thread before it broadcasts the same batch (so that a client that
// registers with the hub and then takes a snapshot misses nothing; it may see a sample twice,
// and the dashboard drops samples older than the snapshot's next_n). One mutex, never held
// while serializing. Nothing here is touched by the real-time thread.

#include <cstddef>
#include <cstdint>
#include <deque>
#include <mutex>
#include <string>
#include <vector>

#include "server/event_source.hpp"
#include "server/rt_loop.hpp"

namespace selftune {

class SampleHistory {
 public:
  struct Limits {
    std::size_t raw_capacity = 12000;
    double bucket_s = 0.1;
    double span_s = 600.0;
    /// Small: a connection serializes the partial blocks itself, on an HTTP thread.
    std::size_t chunk_rows = 250;
  };

  SampleHistory(Limits limits, std::string server, std::int64_t monotonic_to_wall_ns);

  /// The publisher's batch, oldest first.
  void append(const std::vector<LoopRecord>& batch);

  /// The `history` events for a client that connects now, oldest first (coarse rows older
  /// than the raw level, then the raw rows), and a last `history_end` event with `next_n`,
  /// the number of the first sample not in them (null when the history is empty).
  [[nodiscard]] std::vector<EventSource::Event> snapshot() const;

  /// Rows kept (raw, coarse), for tests and the state.
  [[nodiscard]] std::size_t raw_rows() const;
  [[nodiscard]] std::size_t coarse_rows() const;

 private:
  struct Block {
    std::uint64_t id = 0;  ///< unique while this object lives
    std::int64_t n0 = -1;  ///< raw: the first row's sample number; coarse: -1
    std::size_t rows = 0;
    std::vector<double> values;  ///< row-major, stride = columns
    bool closed = false;         ///< full, or ended by a gap in the sample numbers
    EventSource::Event cached;   ///< serialized once closed
  };
  struct Level {
    std::deque<Block> blocks;
    std::size_t rows = 0;
  };
  /// min and max of one bucket, and which came first.
  struct Bucket {
    double index = 0;  ///< floor(t / bucket_s), as a double: any t has one
    std::size_t count = 0;
    std::vector<double> first, min, max, last;
    std::vector<std::size_t> min_at, max_at;
  };

  void reset_columns(int order);
  /// Adds a row; `closed` gets the id of a block it closed.
  void add_row(Level& level, const double* row, std::int64_t n, std::vector<std::uint64_t>& closed);
  void add_to_bucket(const double* row, std::vector<std::uint64_t>& closed);
  void flush_bucket(std::vector<std::uint64_t>& closed);
  Block* find(std::uint64_t id);
  void trim();

  const Limits limits_;
  const std::string server_;
  const std::int64_t monotonic_to_wall_ns_;

  mutable std::mutex mutex_;
  int order_ = 0;  ///< of the rows kept; a change of the estimator's order starts again
  std::vector<std::string> names_;
  Level raw_, coarse_;
  Bucket bucket_;
  std::int64_t next_n_ = -1;
  std::uint64_t next_block_id_ = 1;
  std::vector<double> sample_;  ///< scratch: the sample's row
  std::vector<double> row_;     ///< scratch: a bucket's row
};

}  // namespace selftune
