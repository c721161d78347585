specstream_add_module(layout SOURCES layout.cpp neighbours.cpp merge.cpp patch_records.cpp
  DEPENDS core geom bsp sda PRIVATE_LIBS PkgConfig::LZ4 PkgConfig::XXHASH)
