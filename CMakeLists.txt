cmake_minimum_required(VERSION 3.25)
project(selftune VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(SELFTUNE_WERROR "Treat compiler warnings as errors" OFF)
option(SELFTUNE_BUILD_TESTS "Build the tests" ON)
option(SELFTUNE_BUILD_BENCH "Build the benchmarks" ON)

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(nlohmann_json 3.10 REQUIRED)
find_package(CLI11 2.1 REQUIRED)
find_package(PkgConfig REQUIRED)
# The server's HTTP layer: Boost.Beast and Asio, header-only (Debian libboost-dev). The API
# tests use cpp-httplib as an independent client.
find_package(Boost 1.74 REQUIRED)
pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
find_package(Threads REQUIRED)

add_library(selftune_warnings INTERFACE)
target_compile_options(selftune_warnings INTERFACE -Wall -Wextra -Wpedantic -Wshadow -Wconversion
                       -Wno-sign-conversion $<$<BOOL:${SELFTUNE_WERROR}>:-Werror>)

# core: the algorithms, Eigen and the standard library only.
add_library(selftune_core STATIC core/motor.cpp core/prbs.cpp core/safety_monitor.cpp core/settings.cpp)
target_include_directories(selftune_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(selftune_core PUBLIC Eigen3::Eigen PRIVATE selftune_warnings)
# Eigen's own asserts stay on in Debug; the loop never relies on them.
target_compile_definitions(selftune_core PUBLIC $<$<NOT:$<CONFIG:Debug>>:EIGEN_NO_DEBUG>)

add_library(selftune_sim STATIC drivers/sim/sim_motor.cpp drivers/driver.cpp)
target_link_libraries(selftune_sim PUBLIC selftune_core PRIVATE selftune_warnings)

# Comedi hardware driver (comedilib via pkg-config).
add_subdirectory(drivers/comedi)

# An external plant: a child process speaking text lines over its stdin and stdout.
add_library(selftune_external STATIC drivers/external/external_driver.cpp)
target_link_libraries(selftune_external PUBLIC selftune_sim PRIVATE selftune_warnings)

# The application layer: JSON settings and experiments, the headless runner, the CLI.
add_library(selftune_app STATIC server/json_settings.cpp server/experiment.cpp server/runner.cpp server/batch_plant.cpp
                                server/external_plant_settings.cpp
                                server/csv_log.cpp server/cli.cpp server/rt_loop.cpp server/settings_store.cpp
                                server/status_view.cpp server/stream_hub.cpp server/sample_history.cpp server/run_recorder.cpp
                                server/publisher.cpp server/commissioning_store.cpp server/preset_store.cpp server/experiment_service.cpp server/control_server.cpp
                                server/http_server.cpp
                                server/http_api.cpp server/serve.cpp server/driver_factory.cpp server/replay.cpp)
target_link_libraries(selftune_app PUBLIC selftune_core selftune_sim selftune_external nlohmann_json::nlohmann_json
                      CLI11::CLI11 selftune_comedi Boost::headers Threads::Threads PRIVATE selftune_warnings)
# Asio without its deprecated names; Beast's sources stay in the headers (one translation unit uses them).
target_compile_definitions(selftune_app PRIVATE BOOST_ASIO_NO_DEPRECATED BOOST_BEAST_USE_STD_STRING_VIEW)
target_compile_definitions(selftune_app PUBLIC SELFTUNE_VERSION="${PROJECT_VERSION}"
                           SELFTUNE_WEB_DIR="${PROJECT_SOURCE_DIR}/web")

add_executable(selftune server/main.cpp)
target_link_libraries(selftune PRIVATE selftune_app selftune_warnings)

if(SELFTUNE_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(SELFTUNE_BUILD_BENCH)
  add_subdirectory(bench)
endif()
