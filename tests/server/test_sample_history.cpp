// The stream's sample history: what a connecting dashboard gets, checked against the samples
// that went in (every raw row, and every coarse bucket's extremes against a brute-force pass).
#include <doctest/doctest.h>

#include <nlohmann/json.hpp>

#include <cmath>
#include <map>
#include <vector>

#include "server/sample_history.hpp"
#include "server/status_view.hpp"

using namespace selftune;
using nlohmann::json;

namespace {

constexpr double kTs = 0.001;

LoopRecord record(std::int64_t n, int order = 2) {
  LoopRecord r;
  Sample& s = r.sample;
  s.n = n;
  s.order = order;
  s.t = static_cast<double>(n) * kTs;
  // Values that are not monotonic inside a bucket, so first/last extreme order matters.
  s.y = std::sin(0.37 * static_cast<double>(n)) + 1e-3 * static_cast<double>(n % 7);
  s.u = std::cos(0.11 * static_cast<double>(n * n % 1000));
  s.r = n < 300 ? 0.0 : 1.0;
  s.e = n % 5 == 0 ? NAN : 0.01 * static_cast<double>(n % 13);  // gaps
  s.theta[0] = -1.8 + 1e-4 * static_cast<double>(n);
  r.monotonic_ns = n * 1'000'000;
  return r;
}

void feed(SampleHistory& h, std::int64_t from, std::int64_t to, std::int64_t batch = 50) {
  std::vector<LoopRecord> records;
  for (std::int64_t n = from; n < to; n += batch) {
    records.clear();
    for (std::int64_t k = n; k < std::min(to, n + batch); ++k) records.push_back(record(k));
    h.append(records);
  }
}

struct Parsed {
  std::vector<json> raw, coarse;
  json end;
};

Parsed parse(const std::vector<EventSource::Event>& events) {
  Parsed p;
  REQUIRE(!events.empty());
  for (std::size_t i = 0; i < events.size(); ++i) {
    const json message = json::parse(events[i]->json);
    if (i + 1 == events.size()) {
      REQUIRE(message["event"] == "history_end");
      p.end = message["data"];
      continue;
    }
    REQUIRE(message["event"] == "history");
    const json& data = message["data"];
    (data["level"] == "raw" ? p.raw : p.coarse).push_back(data);
    // Every history event comes before the raw level's first once that has begun.
    if (data["level"] == "coarse") CHECK(p.raw.empty());
  }
  return p;
}

double num(const json& v) { return v.is_null() ? NAN : v.get<double>(); }

}  // namespace

TEST_CASE("the sample history gives every raw sample once, in order, and the next sample's number") {
  SampleHistory h({.raw_capacity = 1000, .bucket_s = 0.01, .span_s = 1.0, .chunk_rows = 64}, "me", 0);
  feed(h, 0, 700);
  const Parsed p = parse(h.snapshot());
  CHECK(p.coarse.empty());  // the raw level still reaches back to the first sample
  std::int64_t expected = 0;
  for (const json& block : p.raw) {
    CHECK(block["server"] == "me");
    REQUIRE(block["n0"] == expected);
    const auto count = block["count"].get<std::int64_t>();
    for (std::int64_t i = 0; i < count; ++i) {
      const LoopRecord r = record(expected + i);
      CHECK(block["t"][i].get<double>() == r.sample.t);
      CHECK(block["y"][i].get<double>() == r.sample.y);
      CHECK(block["a1"][i].get<double>() == r.sample.theta[0]);
      CHECK(block["wall_ms"][i].get<double>() == doctest::Approx(static_cast<double>(expected + i)));
      if (std::isnan(r.sample.e)) CHECK(block["e"][i].is_null());
      CHECK(block["ident"][i].is_number_integer());
    }
    expected += count;
  }
  CHECK(expected == 700);
  CHECK(p.end["next_n"] == 700);
  // The columns are the samples event's, so the dashboard appends both the same way.
  const json live = json::parse(samples_json({record(700)}, 0, "me"));
  for (const auto& name : stream_column_names(2)) {
    CHECK_MESSAGE(live.contains(name), name);
    CHECK_MESSAGE(p.raw.front().contains(name), name);
  }
}

TEST_CASE("beyond the raw level the history keeps every bucket's extremes over its span") {
  const SampleHistory::Limits limits{.raw_capacity = 500, .bucket_s = 0.01, .span_s = 2.0, .chunk_rows = 64};
  SampleHistory h(limits, "me", 0);
  const std::int64_t total = 6000;  // 6 s at 1 kHz: 4 s beyond the span
  feed(h, 0, total, 37);
  const Parsed p = parse(h.snapshot());
  CHECK(p.end["next_n"] == total);

  // Raw: between raw_capacity and raw_capacity + one block of the newest, consecutive.
  std::int64_t raw_rows = 0;
  std::int64_t n = p.raw.front()["n0"].get<std::int64_t>();
  for (const json& block : p.raw) {
    REQUIRE(block["n0"] == n);
    n += block["count"].get<std::int64_t>();
    raw_rows += block["count"].get<std::int64_t>();
  }
  CHECK(n == total);
  CHECK(raw_rows >= 500);
  CHECK(raw_rows < 500 + 64);
  const double raw_start = p.raw.front()["t"][0].get<double>();

  // Coarse: the buckets before the raw level, each as its first and last extreme.
  std::map<long, std::vector<LoopRecord>> buckets;
  for (std::int64_t k = 0; k < total; ++k) {
    const LoopRecord r = record(k);
    buckets[std::lround(std::floor(r.sample.t / limits.bucket_s + 1e-6))].push_back(r);
  }
  std::vector<double> t, y, e;
  for (const json& block : p.coarse) {
    for (std::size_t i = 0; i < block["count"].get<std::size_t>(); ++i) {
      t.push_back(block["t"][i].get<double>());
      y.push_back(num(block["y"][i]));
      e.push_back(num(block["e"][i]));
    }
  }
  REQUIRE(!t.empty());
  CHECK(t.back() < raw_start);
  const double newest = static_cast<double>(total - 1) * kTs;
  CHECK(t.front() <= newest - limits.span_s);  // the whole span is covered ...
  CHECK(t.front() >= newest - limits.span_s - 2 * 64 * limits.bucket_s);  // ... and not much more
  for (std::size_t i = 1; i < t.size(); ++i) REQUIRE(t[i] > t[i - 1]);
  std::size_t checked = 0;
  for (std::size_t i = 0; i + 1 < t.size(); i += 2) {
    const auto& samples = buckets.at(std::lround(std::floor(t[i] / limits.bucket_s + 1e-6)));
    REQUIRE(samples.size() == 10);
    CHECK(t[i] == samples.front().sample.t);
    CHECK(t[i + 1] == samples.back().sample.t);
    std::size_t lo = 0, hi = 0;
    for (std::size_t k = 1; k < samples.size(); ++k) {
      if (samples[k].sample.y < samples[lo].sample.y) lo = k;
      if (samples[k].sample.y > samples[hi].sample.y) hi = k;
    }
    const double first = lo <= hi ? samples[lo].sample.y : samples[hi].sample.y;
    const double second = lo <= hi ? samples[hi].sample.y : samples[lo].sample.y;
    CHECK(y[i] == first);
    CHECK(y[i + 1] == second);
    // A column with gaps keeps its numbers' extremes.
    double emin = INFINITY, emax = -INFINITY;
    for (const auto& s : samples) {
      if (!std::isnan(s.sample.e)) {
        emin = std::min(emin, s.sample.e);
        emax = std::max(emax, s.sample.e);
      }
    }
    CHECK(std::min(e[i], e[i + 1]) == emin);
    CHECK(std::max(e[i], e[i + 1]) == emax);
    ++checked;
  }
  CHECK(checked > 150);
}

TEST_CASE("full history blocks are serialized once and shared by every snapshot") {
  SampleHistory h({.raw_capacity = 1000, .bucket_s = 0.01, .span_s = 1.0, .chunk_rows = 64}, "me", 0);
  feed(h, 0, 300);
  const auto a = h.snapshot();
  const auto b = h.snapshot();
  REQUIRE(a.size() == b.size());
  CHECK(a.front().get() == b.front().get());  // a full block: the same event
  CHECK(a[a.size() - 2].get() != b[b.size() - 2].get());  // the partial block: built each time
  CHECK(a[a.size() - 2]->json == b[b.size() - 2]->json);
}

TEST_CASE("a gap in the sample numbers ends a raw block; an order change or time going back starts again") {
  SampleHistory h({.raw_capacity = 1000, .bucket_s = 0.01, .span_s = 1.0, .chunk_rows = 64}, "me", 0);
  feed(h, 0, 100);
  feed(h, 150, 200);  // records lost between the loop and the publisher
  Parsed p = parse(h.snapshot());
  std::vector<std::pair<std::int64_t, std::int64_t>> spans;
  for (const json& block : p.raw) {
    const auto n0 = block["n0"].get<std::int64_t>();
    spans.emplace_back(n0, n0 + block["count"].get<std::int64_t>());
  }
  for (const auto& [from, to] : spans) CHECK(((to <= 100) || (from >= 150)));
  CHECK(spans.back().second == 200);
  CHECK(p.end["next_n"] == 200);

  h.append({record(200, 3)});
  p = parse(h.snapshot());
  REQUIRE(p.raw.size() == 1);
  CHECK(p.raw[0]["n0"] == 200);
  CHECK(p.raw[0].contains("a3"));

  h.append({record(10, 3)});  // another loop's numbers (never within one server, but safe)
  p = parse(h.snapshot());
  REQUIRE(p.raw.size() == 1);
  CHECK(p.raw[0]["n0"] == 10);
  CHECK(p.end["next_n"] == 11);
}

TEST_CASE("an empty history is one history_end with no next sample") {
  SampleHistory h({}, "me", 0);
  const Parsed p = parse(h.snapshot());
  CHECK(p.raw.empty());
  CHECK(p.coarse.empty());
  CHECK(p.end["next_n"].is_null());
  CHECK(p.end["server"] == "me");
}
