specstream_add_module(io
  SOURCES point_stream.cpp ply_reader.cpp text_readers.cpp writers.cpp
          las_reader.cpp las_writer.cpp ptx_reader.cpp
  DEPENDS core)

# The normals module is not in the top-level module list yet; it is added from here (after
# geom, which it needs) until it is. src/normals/CMakeLists.txt returns early if it was
# already added, so listing it at the top level later is harmless.
if(EXISTS ${PROJECT_SOURCE_DIR}/src/normals/CMakeLists.txt AND NOT TARGET specstream_normals)
  add_subdirectory(${PROJECT_SOURCE_DIR}/src/normals ${PROJECT_BINARY_DIR}/src/normals-via-io)
endif()
