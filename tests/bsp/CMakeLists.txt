specstream_add_test(test_bsp SOURCES bsp_test.cpp LINK specstream_bsp)
