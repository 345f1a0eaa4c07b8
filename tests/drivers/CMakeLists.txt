# Driver tests. test_comedi needs no board; its hardware case runs only when
# SELFTUNE_COMEDI_DEVICE names a device (for example /dev/comedi0).
selftune_test(test_comedi test_comedi.cpp)
target_link_libraries(test_comedi PRIVATE selftune_comedi)
