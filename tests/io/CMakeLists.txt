specstream_add_test(test_io SOURCES io_test.cpp LINK specstream_io)
