# Pictures: splat renderer, colour maps, bitmap font, spectrum plots, PNG files.
# Guarded so that this directory can be pulled in either by the top-level module list or,
# until render is on that list, by tests/render/CMakeLists.txt.
if(NOT TARGET specstream_render)
  specstream_add_module(render SOURCES image.cpp color.cpp camera.cpp splat.cpp plot.cpp
    DEPENDS core geom PRIVATE_LIBS PNG::PNG)
endif()
