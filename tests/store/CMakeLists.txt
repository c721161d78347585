specstream_add_test(test_store SOURCES store_test.cpp LINK specstream_store PkgConfig::LZ4)
# End-to-end through the command; a separate executable so test_store never waits for the CLI.
if(TARGET specstream_io)
  specstream_add_test(test_store_cli SOURCES store_cli_test.cpp
                      LINK specstream_store specstream_io nlohmann_json::nlohmann_json CLI)
endif()
specstream_add_test(test_store_resume SOURCES resume_test.cpp LINK specstream_store)
