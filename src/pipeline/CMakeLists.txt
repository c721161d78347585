specstream_add_module(pipeline SOURCES spectral_model.cpp
  DEPENDS core geom layout sda spectral blend)
