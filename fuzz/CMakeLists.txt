# The parser fuzzers: a standalone CMake project built with clang (libFuzzer, ASan, UBSan) in
# its own tree, because the main build is gcc. scripts/fuzz configures, builds and runs it:
#   cmake -S fuzz -B build/fuzz -G Ninja -DCMAKE_CXX_COMPILER=clang++ && cmake --build build/fuzz
# It compiles the parser, the loop and the simulator straight from the repository; httplib,
# comedilib and CLI11 are not needed.
cmake_minimum_required(VERSION 3.25)
project(selftune_fuzz LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "the fuzzers need clang's libFuzzer: configure with -DCMAKE_CXX_COMPILER=clang++")
endif()

get_filename_component(SELFTUNE_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/.." ABSOLUTE)

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(nlohmann_json 3.10 REQUIRED)

# -O1 -g as libFuzzer recommends; UBSan findings abort instead of printing and going on.
# _GLIBCXX_ASSERTIONS bounds-checks std::array and std::vector: ASan cannot see an overflow
# that stays inside one object (LoopSettings::estimator.theta0 is followed by more fields).
# Eigen's own asserts stay on (no EIGEN_NO_DEBUG), so an index error in the loop aborts too.
set(sanitizers -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer)
add_compile_options(-g -O1 ${sanitizers})
add_compile_definitions(_GLIBCXX_ASSERTIONS)
add_link_options(${sanitizers})

# Everything the parsers, the loop and the headless runner need, instrumented for coverage.
add_library(selftune_fuzzed STATIC
  ${SELFTUNE_ROOT}/core/motor.cpp
  ${SELFTUNE_ROOT}/core/prbs.cpp
  ${SELFTUNE_ROOT}/core/safety_monitor.cpp
  ${SELFTUNE_ROOT}/core/settings.cpp
  ${SELFTUNE_ROOT}/drivers/sim/sim_motor.cpp
  ${SELFTUNE_ROOT}/drivers/external/external_driver.cpp
  ${SELFTUNE_ROOT}/server/json_settings.cpp
  ${SELFTUNE_ROOT}/server/experiment.cpp
  ${SELFTUNE_ROOT}/server/external_plant_settings.cpp
  ${SELFTUNE_ROOT}/server/batch_plant.cpp
  ${SELFTUNE_ROOT}/server/runner.cpp)
target_include_directories(selftune_fuzzed PUBLIC ${SELFTUNE_ROOT})
target_compile_options(selftune_fuzzed PUBLIC -fsanitize=fuzzer-no-link)
target_link_libraries(selftune_fuzzed PUBLIC Eigen3::Eigen nlohmann_json::nlohmann_json)

foreach(target fuzz_command fuzz_experiment)
  add_executable(${target} ${target}.cpp)
  target_link_libraries(${target} PRIVATE selftune_fuzzed)
  target_compile_options(${target} PRIVATE -fsanitize=fuzzer -Wall -Wextra -Wshadow)
  target_link_options(${target} PRIVATE -fsanitize=fuzzer)
endforeach()
