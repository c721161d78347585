specstream_add_test(test_normals SOURCES normals_test.cpp
  LINK specstream_normals specstream_synth specstream_io)
# Throughput and peak memory on a large generated scan (run by hand; see normals_bench.cpp).
add_executable(bench_normals normals_bench.cpp)
target_link_libraries(bench_normals PRIVATE specstream_normals specstream_synth)
specstream_add_test(test_normals_cli SOURCES normals_cli_test.cpp
  LINK specstream_io specstream_store specstream_synth CLI)
specstream_add_test(test_normals_ooc SOURCES out_of_core_test.cpp
  LINK specstream_normals specstream_synth specstream_store specstream_bsp)
# Figures for docs/benchmarks/normals.md (scripts/bench-normals.sh).
add_executable(bench_normals_ooc normals_ooc_bench.cpp)
target_link_libraries(bench_normals_ooc PRIVATE specstream_normals specstream_synth
                      specstream_store specstream_io)
