specstream_add_test(test_geom SOURCES geom_test.cpp LINK specstream_geom)
