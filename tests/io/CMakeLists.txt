specstream_add_test(test_io SOURCES io_test.cpp LINK specstream_io)
specstream_add_test(test_io_las SOURCES las_ptx_test.cpp LINK specstream_io)
# Throughput benchmark (run by hand; see the comment in io_bench.cpp).
add_executable(bench_io io_bench.cpp)
target_link_libraries(bench_io PRIVATE specstream_io)
specstream_add_test(test_io_writer_resume SOURCES writer_resume_test.cpp LINK specstream_io)
