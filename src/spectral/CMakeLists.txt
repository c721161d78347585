set(spectral_deps core sda)
if(TARGET specstream_geom)
  list(APPEND spectral_deps geom)
endif()
specstream_add_module(spectral SOURCES fft.cpp analysis.cpp filter.cpp region.cpp DEPENDS ${spectral_deps}
  PRIVATE_LIBS PkgConfig::FFTW3F)
