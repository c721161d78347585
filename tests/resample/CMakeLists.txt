specstream_add_test(test_resample SOURCES resample_test.cpp
  LINK specstream_resample_model specstream_resample specstream_synth)
specstream_add_test(test_subsample_cli SOURCES subsample_cli_test.cpp
  LINK specstream_io specstream_synth nlohmann_json::nlohmann_json CLI)
specstream_add_test(test_job_resampler SOURCES job_resampler_test.cpp
  LINK specstream_io specstream_synth nlohmann_json::nlohmann_json CLI)
