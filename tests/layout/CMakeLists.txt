specstream_add_test(test_layout SOURCES layout_test.cpp LINK specstream_layout)
specstream_add_test(test_patch_records SOURCES patch_records_test.cpp LINK specstream_layout PkgConfig::LZ4 TBB::tbb)
specstream_add_test(test_records_resume SOURCES records_resume_test.cpp LINK specstream_layout)
