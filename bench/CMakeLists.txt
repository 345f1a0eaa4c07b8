# Benchmarks are programs, not tests: bench/run.sh runs them and records bench/RESULTS.md.
add_executable(bench_core bench_core.cpp)
target_link_libraries(bench_core PRIVATE selftune_app selftune_warnings)
