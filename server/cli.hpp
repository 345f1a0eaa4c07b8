#pragma once
// The `selftune` command line (ARCHITECTURE.md "CLI"). Exit status: 0 success, 2 bad input,
// 1 a failure while running.

namespace selftune {

inline constexpr int kExitOk = 0;
inline constexpr int kExitFailure = 1;
inline constexpr int kExitBadInput = 2;

int cli_main(int argc, char** argv);

}  // namespace selftune
