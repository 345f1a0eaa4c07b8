# Driver tests. test_comedi needs no board; its hardware case runs only when
# SELFTUNE_COMEDI_DEVICE names a device (for example /dev/comedi0).
selftune_test(test_comedi test_comedi.cpp)
target_link_libraries(test_comedi PRIVATE selftune_comedi)

# The fake comedilib (fake_comedi.hpp): every comedilib function the driver calls is wrapped at
# link time; the calibration parser and converters stay the real libcomedi. Whatever links the
# library gets the --wrap flags. --require-defined pulls the fake in wherever the archive sits
# on the link line (its one object defines every __wrap_ symbol).
set(SELFTUNE_COMEDI_WRAPPED
    comedi_open comedi_close comedi_errno comedi_get_driver_name comedi_get_board_name
    comedi_get_n_subdevices comedi_find_subdevice_by_type comedi_get_subdevice_type comedi_get_n_channels
    comedi_get_n_ranges comedi_get_range comedi_get_maxdata comedi_get_subdevice_flags
    comedi_get_default_calibration_path comedi_lock comedi_data_read comedi_data_write)
list(TRANSFORM SELFTUNE_COMEDI_WRAPPED PREPEND "LINKER:--wrap=" OUTPUT_VARIABLE wrap_flags)
add_library(selftune_fake_comedi STATIC fake_comedi.cpp)
target_link_libraries(selftune_fake_comedi PUBLIC selftune_sim selftune_comedi PRIVATE selftune_warnings)
target_link_options(selftune_fake_comedi INTERFACE ${wrap_flags} "LINKER:--require-defined=__wrap_comedi_open")

selftune_test(test_comedi_fake test_comedi_fake.cpp)
target_link_libraries(test_comedi_fake PRIVATE selftune_fake_comedi selftune_comedi)

# Separate binary: the counting operator new applies to the whole program.
selftune_test(test_comedi_no_malloc test_comedi_no_malloc.cpp)
target_link_libraries(test_comedi_no_malloc PRIVATE selftune_fake_comedi selftune_comedi)

# The real selftune against the fake board, for by-hand runs and the server's tests:
#   SELFTUNE_FAKE_COMEDI="calibration_file=/tmp/cal,write_calibration=1" \
#     build/ci/selftune-fakeboard serve --driver comedi --config rig.json
# Built beside selftune.
add_executable(selftune-fakeboard ${PROJECT_SOURCE_DIR}/server/main.cpp)
target_link_libraries(selftune-fakeboard PRIVATE selftune_app selftune_fake_comedi selftune_warnings)
set_target_properties(selftune-fakeboard PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR})

# The external plant driver against real child processes (python3). SERIAL: one case checks
# that a read waits no longer than the period.
selftune_test(test_external SERIAL test_external.cpp)
target_link_libraries(test_external PRIVATE selftune_external)

# Separate binary: the counting operator new applies to the whole program.
selftune_test(test_external_no_malloc test_external_no_malloc.cpp)
target_link_libraries(test_external_no_malloc PRIVATE selftune_external)
