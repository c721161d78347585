specstream_add_module(pipeline SOURCES spectral_model.cpp patch_stages.cpp
  DEPENDS core geom layout sda spectral blend)
