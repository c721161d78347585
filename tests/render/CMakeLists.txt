# The render module is not on the top-level module list yet; pull it in here (guarded, so it
# is defined once either way). Its library then joins the `specstream` interface the command
# links, which the render and spectrum subcommands need.
if(NOT TARGET specstream_render)
  add_subdirectory(${PROJECT_SOURCE_DIR}/src/render ${PROJECT_BINARY_DIR}/src/render)
endif()
specstream_add_test(test_render SOURCES render_test.cpp
  LINK specstream_render specstream_synth specstream_io PNG::PNG CLI)
