specstream_add_test(test_core SOURCES core_test.cpp LINK specstream_core)
