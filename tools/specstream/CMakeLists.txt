# The specstream command. Every cmd_*.cpp here is one subcommand that registers itself.
file(GLOB command_sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cmd_*.cpp)
add_executable(specstream_cli main.cpp support.cpp ${command_sources})
set_target_properties(specstream_cli PROPERTIES OUTPUT_NAME specstream
                      RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/bin)
target_link_libraries(specstream_cli PRIVATE specstream CLI11::CLI11 nlohmann_json::nlohmann_json)
