#include "server/cli.hpp"

int main(int argc, char** argv) { return selftune::cli_main(argc, argv); }
