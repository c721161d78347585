# libFuzzer targets. Configure a separate build with clang:
#   CC=clang CXX=clang++ cmake -S . -B build-fuzz -DSPECSTREAM_FUZZ=ON -DSPECSTREAM_BUILD_TESTS=OFF
# and run scripts/fuzz.sh. Every module may add its own targets here with
#   specstream_add_fuzzer(<name> <source.cpp> LINK specstream_<module> specstream_core ...)
# which builds the target with -fsanitize=fuzzer,address,undefined and instruments the listed
# specstream libraries too (coverage + sanitizers), so bugs inside them are seen, not only in
# the harness. Targets land in <build>/fuzz/.
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "SPECSTREAM_FUZZ needs clang (CC=clang CXX=clang++), found ${CMAKE_CXX_COMPILER_ID}")
endif()

set(SPECSTREAM_FUZZ_SANITIZERS -fsanitize=address,undefined -fno-sanitize-recover=undefined
                               -fno-omit-frame-pointer -g)

function(specstream_fuzz_instrument lib)
  if(NOT TARGET ${lib})
    return()
  endif()
  get_target_property(done ${lib} SPECSTREAM_FUZZ_INSTRUMENTED)
  get_target_property(type ${lib} TYPE)
  if(NOT done AND type STREQUAL "STATIC_LIBRARY")
    target_compile_options(${lib} PRIVATE -fsanitize=fuzzer-no-link ${SPECSTREAM_FUZZ_SANITIZERS})
    set_target_properties(${lib} PROPERTIES SPECSTREAM_FUZZ_INSTRUMENTED ON)
  endif()
endfunction()

function(specstream_add_fuzzer name source)
  cmake_parse_arguments(ARG "" "" "LINK" ${ARGN})
  add_executable(${name} ${source})
  target_compile_options(${name} PRIVATE -fsanitize=fuzzer ${SPECSTREAM_FUZZ_SANITIZERS})
  target_link_options(${name} PRIVATE -fsanitize=fuzzer,address,undefined)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/include ${PROJECT_SOURCE_DIR}/src
                                             ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(${name} PRIVATE ${ARG_LINK})
  set_target_properties(${name} PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/fuzz)
  foreach(lib ${ARG_LINK})
    specstream_fuzz_instrument(${lib})
  endforeach()
endfunction()

# ---- io: point readers (seeds in corpus/<target>/, dictionaries beside them) -------------
specstream_add_fuzzer(fuzz_ply fuzz_ply.cpp LINK specstream_io specstream_core)
specstream_add_fuzzer(fuzz_xyz fuzz_xyz.cpp LINK specstream_io specstream_core)
specstream_add_fuzzer(fuzz_off fuzz_off.cpp LINK specstream_io specstream_core)
specstream_add_fuzzer(fuzz_las fuzz_las.cpp LINK specstream_io specstream_core)
specstream_add_fuzzer(fuzz_ptx fuzz_ptx.cpp LINK specstream_io specstream_core)
specstream_add_fuzzer(fuzz_store fuzz_store.cpp LINK specstream_store specstream_geom specstream_core)
specstream_add_fuzzer(fuzz_records fuzz_records.cpp LINK specstream_layout specstream_core)
