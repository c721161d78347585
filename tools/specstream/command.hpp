// Subcommand registry of the specstream command line.
//
// Each subcommand lives in its own cmd_<name>.cpp and registers itself with a static
// CommandRegistration: its name, its place in `--help`, and a function that adds its CLI11
// subcommand and the callback that runs it. main() builds the app from the registry, runs
// the chosen callback and turns exceptions into one line on stderr and an exit code:
// 0 ok, 1 runtime error (bad input, I/O), 2 usage error.
#pragma once

#include <CLI/CLI.hpp>
#include <functional>
#include <string>
#include <vector>

namespace specstream::cli {

struct CommandSpec {
  std::string name;
  int order;  // position in the help listing
  std::function<void(CLI::App& app)> setup;
};

std::vector<CommandSpec>& command_registry();

struct CommandRegistration {
  CommandRegistration(std::string name, int order, std::function<void(CLI::App&)> setup) {
    command_registry().push_back({std::move(name), order, std::move(setup)});
  }
};

// Global options every subcommand sees.
struct GlobalOptions {
  bool quiet = false;
  int threads = 0;  // 0 = all cores
};
GlobalOptions& global_options();

}  // namespace specstream::cli
