# Browser tests: node:test files that drive Debian's Chromium (/usr/bin/chromium) headless with
# playwright-core from web/node_modules (scripts/install-deps runs `npm ci` in web/) against a
# real `selftune serve` on the simulator. The screenshot goes to the build folder. node-check.cjs
# runs first and fails with one line when this Node.js is older than playwright-core accepts.
find_program(SELFTUNE_NODE node)
if(NOT SELFTUNE_NODE)
  message(STATUS "browser tests: node not found, not registered")
  return()
endif()

set(_browser_env
  "SELFTUNE_BINARY=$<TARGET_FILE:selftune>"
  "SELFTUNE_WEB_DIR=${PROJECT_SOURCE_DIR}/web"
  "SELFTUNE_TEST_OUTPUT=${CMAKE_BINARY_DIR}")

function(selftune_browser_test name file)
  add_test(NAME "browser: ${name}"
           COMMAND ${SELFTUNE_NODE} --require ${CMAKE_CURRENT_SOURCE_DIR}/node-check.cjs
                   --test ${CMAKE_CURRENT_SOURCE_DIR}/${file}
           WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
  # One Chromium and one loop at a time: timing assertions (latency, page load) need the cores.
  set_tests_properties("browser: ${name}" PROPERTIES
    ENVIRONMENT "${_browser_env}" TIMEOUT 240 RUN_SERIAL TRUE)
endfunction()

selftune_browser_test(dashboard dashboard.test.mjs)
selftune_browser_test("token and reconnect" resilience.test.mjs)
selftune_browser_test("history and drawing at scale" history.test.mjs)
selftune_browser_test("clarity and layout" clarity.test.mjs)
selftune_browser_test("tuning tools" tools.test.mjs)
selftune_browser_test("safety: hostile pages, STOP across tabs and under load" safety.test.mjs)
