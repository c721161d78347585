specstream_add_test(test_pipeline SOURCES pipeline_test.cpp engine_test.cpp
  LINK specstream_pipeline specstream_synth specstream_store specstream_io specstream_bsp CLI)
specstream_add_test(test_job SOURCES job_test.cpp LINK specstream_pipeline)
specstream_add_test(test_resume SOURCES resume_cli_test.cpp LINK specstream_io nlohmann_json::nlohmann_json CLI)
specstream_add_test(test_engine_quality SOURCES engine_quality_test.cpp LINK specstream_io specstream_synth
  nlohmann_json::nlohmann_json CLI)
specstream_add_test(test_power_loss SOURCES power_loss_test.cpp LINK specstream_io nlohmann_json::nlohmann_json CLI)
