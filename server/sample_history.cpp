#include "server/sample_history.hpp"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>
#include <variant>

#include "server/status_view.hpp"

namespace selftune {

namespace {

using nlohmann::json;

/// One `history` event: the rows as columns, like a samples event.
EventSource::Event serialize_rows(const std::vector<std::string>& names, const std::string& server, const char* level,
                                  std::int64_t n0, const double* values, std::size_t rows) {
  const std::size_t stride = names.size();
  json out = json::object();
  for (std::size_t c = 0; c < stride; ++c) {
    json column = json::array();
    for (std::size_t i = 0; i < rows; ++i) column.push_back(stream_value(names[c], values[i * stride + c]));
    out[names[c]] = std::move(column);
  }
  out["level"] = level;
  out["n0"] = n0 >= 0 ? json(n0) : json(nullptr);
  out["count"] = rows;
  out["server"] = server;
  return StreamEvent::make("history", out.dump());
}

}  // namespace

SampleHistory::SampleHistory(Limits limits, std::string server, std::int64_t monotonic_to_wall_ns)
    : limits_(limits), server_(std::move(server)), monotonic_to_wall_ns_(monotonic_to_wall_ns) {}

void SampleHistory::reset_columns(int order) {
  order_ = order;
  names_ = stream_column_names(order);
  raw_ = {};
  coarse_ = {};
  bucket_ = {};
  next_n_ = -1;
  sample_.assign(names_.size(), 0.0);
  row_.assign(names_.size(), 0.0);
}

void SampleHistory::add_row(Level& level, const double* row, std::int64_t n, std::vector<std::uint64_t>& closed) {
  const std::size_t stride = names_.size();
  if (!level.blocks.empty()) {
    Block& back = level.blocks.back();
    // Raw blocks hold consecutive samples: a gap (records the publisher never got) ends one.
    if (!back.closed && n >= 0 && n != back.n0 + static_cast<std::int64_t>(back.rows)) {
      back.closed = true;
      closed.push_back(back.id);
    }
  }
  if (level.blocks.empty() || level.blocks.back().closed) {
    Block& fresh = level.blocks.emplace_back();
    fresh.id = next_block_id_++;
    fresh.n0 = n;
    fresh.values.reserve(limits_.chunk_rows * stride);
  }
  Block& block = level.blocks.back();
  block.values.insert(block.values.end(), row, row + stride);
  ++block.rows;
  ++level.rows;
  if (block.rows >= limits_.chunk_rows) {
    block.closed = true;
    closed.push_back(block.id);
  }
}

SampleHistory::Block* SampleHistory::find(std::uint64_t id) {
  for (Level* level : {&raw_, &coarse_}) {
    for (Block& b : level->blocks) {
      if (b.id == id) return &b;
    }
  }
  return nullptr;
}

void SampleHistory::add_to_bucket(const double* row, std::vector<std::uint64_t>& closed) {
  const std::size_t stride = names_.size();
  // The bucket's index, with a millionth of a bucket of slack: t = n Ts is rounded, and
  // 0.03 / 0.01 must not land in bucket 2.
  const double index = std::floor(row[0] / limits_.bucket_s + 1e-6);
  if (bucket_.count > 0 && index != bucket_.index) flush_bucket(closed);
  Bucket& b = bucket_;
  if (b.count == 0) {
    b.index = index;
    b.first.assign(row, row + stride);
    b.min = b.first;
    b.max = b.first;
    b.min_at.assign(stride, 0);
    b.max_at.assign(stride, 0);
  } else {
    for (std::size_t c = 1; c < stride; ++c) {
      // NaN (a gap, e.g. no estimate yet) never becomes an extreme, but an extreme that is NaN
      // gives way to the first number.
      if (row[c] < b.min[c] || (std::isnan(b.min[c]) && !std::isnan(row[c]))) {
        b.min[c] = row[c];
        b.min_at[c] = b.count;
      }
      if (row[c] > b.max[c] || (std::isnan(b.max[c]) && !std::isnan(row[c]))) {
        b.max[c] = row[c];
        b.max_at[c] = b.count;
      }
    }
  }
  b.last.assign(row, row + stride);
  ++b.count;
}

void SampleHistory::flush_bucket(std::vector<std::uint64_t>& closed) {
  Bucket& b = bucket_;
  if (b.count == 1) {
    add_row(coarse_, b.first.data(), -1, closed);
  } else if (b.count > 1) {
    // Two rows: the extreme that came first at the bucket's first time, the other at its last.
    const std::size_t stride = names_.size();
    row_[0] = b.first[0];
    for (std::size_t c = 1; c < stride; ++c) row_[c] = b.min_at[c] <= b.max_at[c] ? b.min[c] : b.max[c];
    add_row(coarse_, row_.data(), -1, closed);
    row_[0] = b.last[0];
    for (std::size_t c = 1; c < stride; ++c) row_[c] = b.min_at[c] <= b.max_at[c] ? b.max[c] : b.min[c];
    add_row(coarse_, row_.data(), -1, closed);
  }
  b.count = 0;
}

void SampleHistory::trim() {
  while (raw_.blocks.size() > 1 && raw_.blocks.front().closed &&
         raw_.rows - raw_.blocks.front().rows >= limits_.raw_capacity) {
    raw_.rows -= raw_.blocks.front().rows;
    raw_.blocks.pop_front();
  }
  if (raw_.blocks.empty()) return;
  const Block& newest = raw_.blocks.back();
  const double t_newest = newest.values[(newest.rows - 1) * names_.size()];
  const std::size_t stride = names_.size();
  // Whole blocks only, so the serialized ones stay valid; and never more rows than the span
  // can hold at two per bucket (with a margin), whatever the times do.
  const auto max_coarse = static_cast<std::size_t>(2.0 * limits_.span_s / limits_.bucket_s) + 4 * limits_.chunk_rows;
  while (coarse_.blocks.size() > 1 && coarse_.blocks.front().closed) {
    const Block& oldest = coarse_.blocks.front();
    const double t_last = oldest.values[(oldest.rows - 1) * stride];
    if (!(t_last < t_newest - limits_.span_s) && coarse_.rows <= max_coarse) break;
    coarse_.rows -= oldest.rows;
    coarse_.blocks.pop_front();
  }
}

void SampleHistory::append(const std::vector<LoopRecord>& batch) {
  if (batch.empty()) return;
  std::vector<std::uint64_t> closed;
  std::unique_lock lock(mutex_);
  for (const LoopRecord& r : batch) {
    const Sample& s = r.sample;
    if (s.order != order_ || (next_n_ >= 0 && s.n < next_n_)) reset_columns(s.order);
    stream_row(r, order_, monotonic_to_wall_ns_, sample_.data());
    add_row(raw_, sample_.data(), s.n, closed);
    add_to_bucket(sample_.data(), closed);
    next_n_ = s.n + 1;
  }
  trim();
  // Closed blocks are serialized with the lock released: only this thread adds, changes or
  // removes blocks (and a deque keeps references to its elements); snapshot() only reads.
  const std::vector<std::string> names = names_;
  std::vector<Block*> work;
  for (std::uint64_t id : closed) {
    if (Block* b = find(id)) work.push_back(b);  // not trimmed already
  }
  lock.unlock();
  for (Block* block : work) {
    auto event = serialize_rows(names, server_, block->n0 >= 0 ? "raw" : "coarse", block->n0, block->values.data(),
                                block->rows);
    std::lock_guard relock(mutex_);
    block->cached = std::move(event);
  }
}

std::vector<EventSource::Event> SampleHistory::snapshot() const {
  struct Copy {
    const char* level;
    std::int64_t n0;
    std::vector<double> values;
    std::size_t rows;
  };
  std::vector<std::variant<EventSource::Event, Copy>> pieces;
  std::vector<std::string> names;
  std::int64_t next_n = -1;
  {
    std::lock_guard lock(mutex_);
    names = names_;
    next_n = next_n_;
    const std::size_t stride = names_.size();
    const double raw_start = raw_.blocks.empty() ? INFINITY : raw_.blocks.front().values[0];
    for (const Block& b : coarse_.blocks) {
      const double t_last = b.values[(b.rows - 1) * stride];
      if (b.cached && t_last < raw_start) {
        pieces.emplace_back(b.cached);
        continue;
      }
      std::size_t rows = 0;
      while (rows < b.rows && b.values[rows * stride] < raw_start) ++rows;
      if (rows > 0) {
        pieces.emplace_back(Copy{"coarse", -1, std::vector<double>(b.values.begin(), b.values.begin() + rows * stride), rows});
      }
      if (rows < b.rows) break;
    }
    for (const Block& b : raw_.blocks) {
      if (b.cached) {
        pieces.emplace_back(b.cached);
      } else {
        pieces.emplace_back(Copy{"raw", b.n0, b.values, b.rows});
      }
    }
  }
  std::vector<EventSource::Event> out;
  out.reserve(pieces.size() + 1);
  for (auto& piece : pieces) {
    if (auto* event = std::get_if<EventSource::Event>(&piece)) {
      out.push_back(std::move(*event));
    } else {
      const Copy& c = std::get<Copy>(piece);
      out.push_back(serialize_rows(names, server_, c.level, c.n0, c.values.data(), c.rows));
    }
  }
  json end = {{"server", server_}, {"next_n", next_n >= 0 ? json(next_n) : json(nullptr)}};
  out.push_back(StreamEvent::make("history_end", end.dump()));
  return out;
}

std::size_t SampleHistory::raw_rows() const {
  std::lock_guard lock(mutex_);
  return raw_.rows;
}

std::size_t SampleHistory::coarse_rows() const {
  std::lock_guard lock(mutex_);
  return coarse_.rows;
}

}  // namespace selftune
