"""The one user-facing exception type.

Anything a user can fix (a bad option, a malformed file, a config that does not match a
workdir) raises `TacMAEError` with one clear sentence. The CLI prints it as one line and
exits with status 2; library callers can catch it like any other exception.
"""


class TacMAEError(ValueError):
    """Bad input or configuration, described in one sentence."""
