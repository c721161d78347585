# The chunked point store (docs/store-format.md).
set(store_depends core)
if(TARGET specstream_geom)
  list(APPEND store_depends geom)
endif()
specstream_add_module(store
  SOURCES format.cpp writer.cpp reader.cpp spacing.cpp
  DEPENDS ${store_depends}
  PRIVATE_LIBS PkgConfig::LZ4 PkgConfig::XXHASH Boost::headers)
