specstream_add_test(test_store SOURCES store_test.cpp LINK specstream_store PkgConfig::LZ4)
