specstream_add_test(test_synth SOURCES synth_test.cpp LINK specstream_synth)
