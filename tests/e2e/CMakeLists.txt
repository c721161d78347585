specstream_add_test(test_e2e SOURCES real_scans_test.cpp cli_test.cpp
  LINK specstream_io specstream_synth CLI)
specstream_add_test(test_user_guide SOURCES user_guide_test.cpp LINK specstream_io CLI)
specstream_add_test(test_verify SOURCES verify_cli_test.cpp
  LINK specstream_io nlohmann_json::nlohmann_json CLI)
specstream_add_test(test_local_editing SOURCES roi_test.cpp
  LINK specstream_io specstream_synth specstream_spectral nlohmann_json::nlohmann_json CLI)
