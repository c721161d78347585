#include "specstream/core/interrupt.hpp"

#include <atomic>
#include <csignal>
#include <cstring>

namespace specstream {
namespace {

std::atomic<int> g_signal{0};

extern "C" void on_signal(int sig) {
  g_signal.store(sig, std::memory_order_relaxed);
  // A second signal of the same kind ends the process the usual way.
  std::signal(sig, SIG_DFL);
}

}  // namespace

Interrupted::Interrupted(int signal)
    : Error(std::string("interrupted by ") + (signal == SIGTERM ? "SIGTERM" : "SIGINT") +
            "; the work done so far is kept, run the same command again (or add --resume) "
            "to continue"),
      signal_(signal) {}

void install_interrupt_handlers() {
  struct sigaction sa;
  std::memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_signal;
  sigemptyset(&sa.sa_mask);
  sa.sa_flags = 0;  // no SA_RESTART needed: fileio retries EINTR itself
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);
}

int interrupt_signal() { return g_signal.load(std::memory_order_relaxed); }

void throw_if_interrupted() {
  if (const int s = interrupt_signal()) throw Interrupted(s);
}

void set_interrupt_for_test(int signal) { g_signal.store(signal); }

}  // namespace specstream
