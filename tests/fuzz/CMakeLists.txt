# The parser fuzzers (fuzz/, docs/fuzzing.md): scripts/fuzz builds them with clang in its own
# tree, build/fuzz, replays fuzz/regressions/ and runs each target for 20 s. Serial: it
# compiles and then keeps a core busy.
add_test(NAME "fuzz: parsers (bounded)" COMMAND ${PROJECT_SOURCE_DIR}/scripts/fuzz 20
         WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
set_tests_properties("fuzz: parsers (bounded)" PROPERTIES TIMEOUT 900 RUN_SERIAL TRUE SKIP_RETURN_CODE 77)
