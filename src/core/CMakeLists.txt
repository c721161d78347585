specstream_add_module(core
  SOURCES error.cpp file_io.cpp units.cpp memory.cpp checksum.cpp progress.cpp interrupt.cpp blob.cpp
  PUBLIC_LIBS Eigen3::Eigen TBB::tbb Threads::Threads
  PRIVATE_LIBS PkgConfig::XXHASH)
