specstream_add_test(test_pipeline SOURCES pipeline_test.cpp
  LINK specstream_pipeline specstream_synth)
