// Fuzz target: the las reader on arbitrary bytes (see fuzz_reader.hpp).
#include "fuzz_reader.hpp"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  specstream::fuzz::run_reader(data, size, "las");
  return 0;
}
