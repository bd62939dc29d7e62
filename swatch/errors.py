"""What counts as bad input, and its one-line report (shared by the CLI and the MPI abort).

Bad input (a wrong option value, a missing or damaged file, a model from elsewhere) gets one
line naming it, on one rank or many; anything else is a bug and keeps its traceback.
`SWATCH_DEBUG=1` shows the traceback for bad input too.
"""

from __future__ import annotations

import os

#: exception types that mean bad input
EXPECTED_ERRORS = (ValueError, OSError, KeyError, RuntimeError)


def one_line(exc: BaseException) -> str | None:
    """The one-line message for bad input, or None (a bug, or SWATCH_DEBUG is set)."""
    if not isinstance(exc, EXPECTED_ERRORS) or os.environ.get("SWATCH_DEBUG"):
        return None
    return str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
