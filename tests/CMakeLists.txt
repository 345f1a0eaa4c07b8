find_package(doctest REQUIRED)
include(doctest)

add_library(selftune_test_main STATIC test_main.cpp)
target_link_libraries(selftune_test_main PUBLIC doctest::doctest)

# selftune_test(NAME [SERIAL] SOURCES...): a doctest binary, each TEST_CASE a ctest test.
# SERIAL: its tests measure timing and run alone.
function(selftune_test name)
  cmake_parse_arguments(PARSE_ARGV 1 ARG "SERIAL" "" "")
  add_executable(${name} ${ARG_UNPARSED_ARGUMENTS})
  target_link_libraries(${name} PRIVATE selftune_test_main selftune_warnings)
  target_compile_definitions(${name} PRIVATE SELFTUNE_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
                                             SELFTUNE_BINARY="$<TARGET_FILE:selftune>")
  set(serial FALSE)
  if(ARG_SERIAL)
    set(serial TRUE)
  endif()
  doctest_discover_tests(${name} TEST_PREFIX "${name}: " PROPERTIES TIMEOUT 600 RUN_SERIAL ${serial})
endfunction()

selftune_test(test_core
  core/test_motor.cpp core/test_prbs.cpp core/test_erls.cpp core/test_pd.cpp
  core/test_pole_placement.cpp core/test_loop.cpp core/test_sim.cpp core/test_sim_rig.cpp core/test_commissioning.cpp
  core/test_safety_monitor.cpp core/test_iv.cpp core/test_friction.cpp core/test_supervisor.cpp
  core/test_response_monitor.cpp core/test_robustness.cpp)
target_link_libraries(test_core PRIVATE selftune_core selftune_sim)

# Separate binary: EIGEN_RUNTIME_NO_MALLOC and a counting operator new apply to the whole program.
selftune_test(test_no_malloc core/test_no_malloc.cpp)
target_link_libraries(test_no_malloc PRIVATE selftune_core selftune_sim)

selftune_test(test_app
  server/test_json_settings.cpp server/test_experiment.cpp server/test_scenarios.cpp server/test_supervision.cpp
  server/test_cli.cpp server/test_sample_history.cpp)
target_link_libraries(test_app PRIVATE selftune_app)
add_dependencies(test_app selftune)

# Headless API tests: real `selftune serve` processes on free ports, a real HTTP client.
selftune_test(test_api SERIAL server/test_api.cpp)
target_link_libraries(test_api PRIVATE PkgConfig::HTTPLIB nlohmann_json::nlohmann_json Threads::Threads)
add_dependencies(test_api selftune)

# Reliability: malformed requests, injected faults, load, SIGKILL, memory.
selftune_test(test_reliability SERIAL server/test_reliability.cpp)
target_link_libraries(test_reliability PRIVATE PkgConfig::HTTPLIB nlohmann_json::nlohmann_json Threads::Threads)
add_dependencies(test_reliability selftune)

# Safety: stream churn, hostile pages, slowloris and floods, storage faults, STOP without HTTP.
selftune_test(test_safety SERIAL server/test_safety.cpp)
target_link_libraries(test_safety PRIVATE PkgConfig::HTTPLIB nlohmann_json::nlohmann_json Threads::Threads)
add_dependencies(test_safety selftune)

# A first run on a rig: the commissioning check, the refusals of --driver comedi.
selftune_test(test_rig SERIAL server/test_rig.cpp)
target_link_libraries(test_rig PRIVATE PkgConfig::HTTPLIB nlohmann_json::nlohmann_json Threads::Threads)
add_dependencies(test_rig selftune selftune-fakeboard)
target_compile_definitions(test_rig PRIVATE SELFTUNE_FAKEBOARD_BINARY="$<TARGET_FILE:selftune-fakeboard>")

# An external plant (a Python child process) in `selftune run` and `selftune serve`.
selftune_test(test_external_plant SERIAL server/test_external_plant.cpp)
target_link_libraries(test_external_plant PRIVATE selftune_app PkgConfig::HTTPLIB)
add_dependencies(test_external_plant selftune)

# The lab-servo rig as an external Python plant (tests/plants/lab_servo_plant.py) against the simulator.
selftune_test(test_external_lab_servo server/test_external_lab_servo.cpp)
target_link_libraries(test_external_lab_servo PRIVATE selftune_app)

add_subdirectory(drivers)
add_subdirectory(browser)
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/fuzz/CMakeLists.txt)
  add_subdirectory(fuzz)
endif()
