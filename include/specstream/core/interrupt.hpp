// Graceful interruption: SIGINT / SIGTERM set a flag instead of killing the process, and long
// phases poll it at their unit boundaries, commit what they finished and throw Interrupted.
//
// Why: a user who presses Ctrl-C in the middle of a two-hour job must not lose the work done;
// the job directory is left in a state `--resume` continues from. A second signal of the same
// kind, or a phase that polls nothing, still gets the default behaviour after the grace period
// (the handler re-arms the default disposition), so Ctrl-C twice always stops the process.
#pragma once

#include <string>

#include "specstream/core/error.hpp"

namespace specstream {

// Thrown by throw_if_interrupted(); the command line exits 128 + signal (130 / 143).
class Interrupted : public Error {
 public:
  explicit Interrupted(int signal);
  int signal() const { return signal_; }

 private:
  int signal_;
};

// Installs the SIGINT/SIGTERM handlers (idempotent).
void install_interrupt_handlers();
// The signal received since installation, or 0.
int interrupt_signal();
// Throws Interrupted if a signal was received.
void throw_if_interrupted();
// For tests: pretend `signal` arrived (0 clears).
void set_interrupt_for_test(int signal);

}  // namespace specstream
