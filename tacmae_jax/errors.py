"""The user-facing exception types.

Anything a user can fix (a bad option, a malformed file, a config that does not match a
workdir, a full disk) raises `TacMAEError` with one clear sentence. The CLI prints it as one
line and exits with status 2; library callers can catch it like any other exception.

A run stopped by SIGTERM or SIGINT raises `Preempted` once it has saved what it had; the CLI
exits with `PREEMPTED_EXIT`, and the same command continues the run.
"""

# sysexits.h EX_TEMPFAIL: a temporary failure, the caller is invited to retry.
PREEMPTED_EXIT = 75


class TacMAEError(ValueError):
    """Bad input or configuration, described in one sentence."""


class Preempted(KeyboardInterrupt):
    """The run was stopped by a signal after saving its progress; start it again to continue.

    A `KeyboardInterrupt`, so that code cleaning up after Ctrl-C (temporary folders, worker
    processes) treats it alike, and no `except Exception` swallows it. `signal_name` names
    the signal ("SIGTERM", "SIGINT")."""

    def __init__(self, message: str, signal_name: str = "SIGTERM"):
        super().__init__(message)
        self.signal_name = signal_name
