// The specstream command: builds the subcommands from the registry and maps errors to exit
// codes (0 ok, 1 runtime error, 2 usage error).
#include <algorithm>
#include <cstdio>
#include <iostream>
#include <new>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/interrupt.hpp"
#include "specstream/core/progress.hpp"

namespace specstream::cli {

std::vector<CommandSpec>& command_registry() {
  static std::vector<CommandSpec> registry;
  return registry;
}

GlobalOptions& global_options() {
  static GlobalOptions options;
  return options;
}

}  // namespace specstream::cli

int main(int argc, char** argv) {
  using namespace specstream;
  CLI::App app{"specstream: out-of-core spectral processing of point-sampled geometry"};
  app.set_version_flag("--version", std::string("specstream ") + SPECSTREAM_VERSION);
  app.require_subcommand(1);
  app.fallthrough();
  // Set before any subcommand callback runs, so every command's progress reporters are quiet.
  app.add_flag("-q,--quiet", cli::global_options().quiet, "No progress output")
      ->each([](const std::string&) { set_progress_quiet(true); });
  app.add_option("--threads", cli::global_options().threads,
                 "Worker threads (default: all cores)")
      ->check(CLI::NonNegativeNumber);
  auto& registry = cli::command_registry();
  std::sort(registry.begin(), registry.end(),
            [](const auto& a, const auto& b) { return a.order < b.order; });
  for (auto& spec : registry) spec.setup(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::CallForHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForAllHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForVersion& e) {
    return app.exit(e);
  } catch (const CLI::ParseError& e) {
    std::cerr << "specstream: " << e.what() << " (see --help)\n";
    return 2;
  } catch (const UsageError& e) {
    std::cerr << "specstream: " << e.what() << "\n";
    return 2;
  } catch (const Interrupted& e) {
    std::cerr << "specstream: " << e.what() << "\n";
    return 128 + e.signal();
  } catch (const std::bad_alloc&) {
    std::cerr << "specstream: out of memory\n";
    return 1;
  } catch (const std::exception& e) {
    std::cerr << "specstream: error: " << e.what() << "\n";
    return 1;
  }
  return 0;
}
