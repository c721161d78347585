specstream_add_test(test_e2e SOURCES real_scans_test.cpp cli_test.cpp
  LINK specstream_io specstream_synth CLI)
