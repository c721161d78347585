# geom is a header-only module until it grows sources; depend on it when it is a target.
set(sda_deps core)
if(TARGET specstream_geom)
  list(APPEND sda_deps geom)
endif()
specstream_add_module(sda SOURCES frame.cpp solver.cpp DEPENDS ${sda_deps})
