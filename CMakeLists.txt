cmake_minimum_required(VERSION 3.20)
project(specstream VERSION 0.1.0 LANGUAGES CXX)

# Release by default, but never override what the user asked for.
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(SPECSTREAM_BUILD_TESTS "Build the GoogleTest suite" ON)
option(SPECSTREAM_SANITIZE "Build with AddressSanitizer and UBSan" OFF)
option(SPECSTREAM_FUZZ "Build libFuzzer targets (needs clang)" OFF)
option(SPECSTREAM_WERROR "Treat warnings as errors" OFF)
# jemalloc as the heap allocator of every program built here (not under the sanitizers, which
# bring their own): it keeps freed pages for the next blocks of their size instead of mapping
# and faulting them in again, which on the benchmark machine (a page fault ~10 us) took the
# 200 M re-filter from 48-50 s to 42-44 s. core/memory.hpp says what changes with it.
option(SPECSTREAM_JEMALLOC "Link jemalloc as the heap allocator" ON)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

find_package(PkgConfig REQUIRED)
pkg_check_modules(FFTW3F REQUIRED IMPORTED_TARGET fftw3f)
pkg_check_modules(LZ4 REQUIRED IMPORTED_TARGET liblz4)
pkg_check_modules(XXHASH REQUIRED IMPORTED_TARGET libxxhash)
find_package(Eigen3 3.3 REQUIRED CONFIG)
find_package(TBB REQUIRED CONFIG)
find_package(Boost 1.71 REQUIRED)
find_package(CLI11 REQUIRED CONFIG)
find_package(nlohmann_json 3 REQUIRED CONFIG)
find_package(PNG REQUIRED)
find_package(Threads REQUIRED)

add_library(specstream_options INTERFACE)
target_compile_options(specstream_options INTERFACE -Wall -Wextra)
if(SPECSTREAM_WERROR)
  target_compile_options(specstream_options INTERFACE -Werror)
endif()
if(SPECSTREAM_SANITIZE)
  # UBSan's vptr check is off: oneTBB's flow graph (2021.8) casts its task objects down in a
  # way the check flags inside TBB's own headers (_flow_graph_impl.h), which stops every
  # flow-graph run. Every other UBSan check stays on and fatal.
  target_compile_options(specstream_options INTERFACE -fsanitize=address,undefined
                         -fno-sanitize=vptr -fno-sanitize-recover=all -fno-omit-frame-pointer)
  target_link_options(specstream_options INTERFACE -fsanitize=address,undefined
                      -fno-sanitize=vptr)
endif()

if(SPECSTREAM_JEMALLOC AND NOT SPECSTREAM_SANITIZE AND NOT SPECSTREAM_FUZZ)
  pkg_check_modules(JEMALLOC REQUIRED IMPORTED_TARGET jemalloc)
  target_link_libraries(specstream_options INTERFACE PkgConfig::JEMALLOC)
  target_compile_definitions(specstream_options INTERFACE SPECSTREAM_WITH_JEMALLOC=1)
endif()

# Each module is its own static library, specstream_<module>, linking only the modules below it
# (ARCHITECTURE.md, "Modules"). `specstream` is the whole library for the command and tools.
#   specstream_add_module(NAME SOURCES a.cpp ... DEPENDS core geom ... PRIVATE_LIBS Pkg::X ...)
add_library(specstream INTERFACE)
function(specstream_add_module name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPENDS;PUBLIC_LIBS;PRIVATE_LIBS" ${ARGN})
  add_library(specstream_${name} STATIC ${ARG_SOURCES})
  target_include_directories(specstream_${name} PUBLIC ${PROJECT_SOURCE_DIR}/include
                                                PRIVATE ${PROJECT_SOURCE_DIR}/src)
  target_compile_definitions(specstream_${name} PUBLIC SPECSTREAM_VERSION="${PROJECT_VERSION}")
  set(deps)
  foreach(dep ${ARG_DEPENDS})
    list(APPEND deps specstream_${dep})
  endforeach()
  target_link_libraries(specstream_${name} PUBLIC specstream_options ${deps} ${ARG_PUBLIC_LIBS}
                                           PRIVATE ${ARG_PRIVATE_LIBS})
  target_link_libraries(specstream INTERFACE specstream_${name})
endfunction()

foreach(module core geom io normals store synth bsp layout sda spectral blend resample render pipeline)
  if(EXISTS ${PROJECT_SOURCE_DIR}/src/${module}/CMakeLists.txt)
    add_subdirectory(src/${module})
  endif()
endforeach()

add_subdirectory(tools/specstream)

if(SPECSTREAM_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED CONFIG)
  include(GoogleTest)
  add_subdirectory(tests)
endif()

if(SPECSTREAM_FUZZ)
  add_subdirectory(fuzz)
endif()
