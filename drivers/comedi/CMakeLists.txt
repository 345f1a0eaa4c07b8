# Comedi hardware driver (comedilib via pkg-config).
find_package(PkgConfig REQUIRED)
pkg_check_modules(COMEDI REQUIRED IMPORTED_TARGET comedilib)

add_library(selftune_comedi STATIC comedi_driver.cpp)
target_link_libraries(selftune_comedi PUBLIC selftune_core PkgConfig::COMEDI PRIVATE selftune_warnings)
