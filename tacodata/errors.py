"""The one exception type for mistakes a user can cause (CONTRACT §5).

The CLI prints it as a single ``error: ...`` line and exits with status 2; library callers can
catch it like any exception.
"""


class TacoError(Exception):
    """Bad input: a missing or malformed file, a wrong shape, an existing output path, ..."""
