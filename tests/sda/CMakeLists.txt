specstream_add_test(test_sda SOURCES sda_test.cpp LINK specstream_sda)
