"""Errors with a meaning for the user, each mapped to a CLI exit code; :data:`EXIT_CODES` is the one
table of the codes (the CLI's ``--help``, the README and the command-line reference show it).

- :class:`ScenarioError` (exit 2): bad input. The message names the file and the field.
- :class:`DivergenceError` (exit 3): the simulation left physical bounds or produced NaN.
  The message names the simulated time and the offending state.
- :class:`OutputError` (exit 4): the output could not be written (no space left, no permission);
  the partial output is removed.
"""

from __future__ import annotations

import errno

EXIT_OK = 0
EXIT_BUG = 70  # EX_SOFTWARE of BSD's sysexits.h
EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_OUTPUT = 4
EXIT_INTERRUPTED = 130

# every exit code of the ``rigsim`` command and its meaning, in order
EXIT_CODES = {
    EXIT_OK: "success; also when the reader of the output stops early (rigsim signals | head): the rest of "
             "the output is not written",
    EXIT_BAD_INPUT: "bad input: the message names the file and the field; nothing is written",
    EXIT_DIVERGED: "the simulation diverged: the message names the simulated time and the state; the run "
                   "folder is kept up to the divergence, its status \"diverged\"",
    EXIT_OUTPUT: "the output could not be written (a full disk, a read-only folder); the partial output is "
                 "removed",
    EXIT_BUG: "an internal error (a bug): a short message names the exception and the file its traceback "
              "is written to",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C or SIGTERM): the log and the run folder are finished with status "
                      "\"interrupted\"",
}


class RigsimError(Exception):
    """Base class of the errors rigsim reports to the user."""

    exit_code = EXIT_BUG


class ScenarioError(RigsimError, ValueError):
    """A scenario, sweep or parameter file (or override) is malformed or non-physical."""

    exit_code = EXIT_BAD_INPUT


class UserCodeError(ScenarioError):
    """A user's controller or monitor (``module:object`` in the scenario) failed: its factory raised, its
    kernels do not compile, or it raised while the rig ran. The message names it and, mid-run, the time."""


class DivergenceError(RigsimError, RuntimeError):
    """The simulation diverged: NaN, or a state beyond its physical bound.

    Attributes
    ----------
    time_s: simulated time at which the divergence is detected.
    state: name of the offending state (joint, signal).
    value: its value.
    """

    exit_code = EXIT_DIVERGED

    def __init__(self, time_s: float, state: str, value: float, bound: float | None = None, note: str = ""):
        self.time_s = time_s
        self.state = state
        self.value = value
        self.bound = bound
        what = f"{state} = {value:.6g}"
        if value != value:  # NaN: no bound to be beyond
            what += " (not finite)" if "not finite" not in state else ""
        elif bound is not None:
            what += f" beyond its bound {bound:.6g}"
        super().__init__(f"simulation diverged at t = {time_s:.6f} s: {what}" + (f"; {note}" if note else ""))


class OutputError(RigsimError, OSError):
    """Writing the output failed (a full disk, a read-only folder); nothing partial is left behind."""

    exit_code = EXIT_OUTPUT

    @staticmethod
    def reason(exc: OSError) -> str:
        """'no space left on the device (FILE)', or the system's words for another failure."""
        why = "no space left on the device" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
        return why + (f" ({exc.filename})" if getattr(exc, "filename", None) else "")

    @classmethod
    def from_os_error(cls, exc: OSError, what: str) -> "OutputError":
        return cls(f"cannot write {what}: {cls.reason(exc)}; the partial output was removed")
