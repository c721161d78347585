specstream_add_module(pipeline SOURCES spectral_model.cpp patch_stages.cpp engine.cpp job.cpp
  DEPENDS core geom io store bsp layout sda spectral blend
  PUBLIC_LIBS nlohmann_json::nlohmann_json)
