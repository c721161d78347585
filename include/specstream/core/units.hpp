// Parsing of human-written quantities: byte sizes ("512MiB", "1.5GB", "4096") and counts
// ("2M", "460800"). Throws UsageError naming the text when it cannot be parsed.
#pragma once

#include <cstdint>
#include <string>

namespace specstream {

uint64_t parse_byte_size(const std::string& text);
uint64_t parse_count(const std::string& text);
std::string format_bytes(uint64_t bytes);

}  // namespace specstream
