specstream_add_test(test_synth SOURCES synth_test.cpp LINK specstream_synth)
# End-to-end: runs the built `specstream generate` and `specstream compare`.
specstream_add_test(test_synth_cli SOURCES synth_cli_test.cpp
  LINK nlohmann_json::nlohmann_json CLI)
