# synth: analytic test surfaces, the synthetic scan generator, distance measurement.
# geom is header-only today; link its library only if one exists.
set(synth_depends core)
if(TARGET specstream_geom)
  list(APPEND synth_depends geom)
endif()
specstream_add_module(synth
  SOURCES surface.cpp generate.cpp measure.cpp nearest.cpp
  DEPENDS ${synth_depends}
  PUBLIC_LIBS TBB::tbb)
