# One GoogleTest executable per module (tests/<module>/), plus end-to-end tests (tests/e2e/).
#   specstream_add_test(NAME SOURCES a.cpp ... LINK specstream_io ... [CLI])
# links gtest_main and the named module libraries, and registers every TEST with CTest.
# With CLI the test also depends on the built command; SPECSTREAM_CLI is its path.
function(specstream_add_test name)
  cmake_parse_arguments(ARG "CLI" "" "SOURCES;LINK" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LINK} GTest::gtest_main)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/src ${PROJECT_SOURCE_DIR}/tests)
  target_compile_definitions(${name} PRIVATE
    SPECSTREAM_CLI="${PROJECT_BINARY_DIR}/bin/specstream"
    SPECSTREAM_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    SPECSTREAM_BINARY_DIR="${PROJECT_BINARY_DIR}")
  if(ARG_CLI)
    add_dependencies(${name} specstream_cli)
  endif()
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900)
endfunction()

file(GLOB module_dirs LIST_DIRECTORIES true ${CMAKE_CURRENT_SOURCE_DIR}/*)
foreach(dir ${module_dirs})
  if(IS_DIRECTORY ${dir} AND EXISTS ${dir}/CMakeLists.txt)
    add_subdirectory(${dir})
  endif()
endforeach()
