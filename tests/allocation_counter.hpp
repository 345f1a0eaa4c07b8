#pragma once
// Counts heap allocations in a scope, to prove that a real-time path allocates nothing. It
// replaces the global operator new of the whole program: include it in one source file of a
// test binary that is about allocation only.

#include <atomic>
#include <cstdlib>
#include <new>

namespace selftune::testing {

inline std::atomic<long> g_allocations{0};
inline std::atomic<bool> g_counting{false};

/// Counts the allocations made while it lives (any thread).
class CountAllocations {
 public:
  CountAllocations() {
    g_allocations = 0;
    g_counting = true;
  }
  ~CountAllocations() { g_counting = false; }
  CountAllocations(const CountAllocations&) = delete;
  CountAllocations& operator=(const CountAllocations&) = delete;
  [[nodiscard]] long count() const { return g_allocations.load(); }
};

}  // namespace selftune::testing

void* operator new(std::size_t size) {
  if (selftune::testing::g_counting.load(std::memory_order_relaxed)) {
    selftune::testing::g_allocations.fetch_add(1, std::memory_order_relaxed);
  }
  if (void* p = std::malloc(size == 0 ? 1 : size)) return p;
  throw std::bad_alloc();
}
// The replacement operator new above allocates with malloc, so free is the matching release.
// GCC 12 does not know that once a delete is inlined next to a new (it depends on how much of
// the caller it inlines) and warns: a false positive.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
#endif
void operator delete(void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif
