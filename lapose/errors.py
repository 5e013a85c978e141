"""The one exception type for failures the user can fix that are not a ``ValueError`` / ``OSError``.

The command line prints every :class:`UserError` (like ``ValueError`` and ``OSError``) as
``lapose: error: <message>`` and exits with 2, without a traceback (docs/reliability.md); library
callers catch it like any exception.  Nothing here imports anything.
"""


class UserError(Exception):
    """A failure the user can fix (a missing tool, a folder that is not ours, …); the message says how."""
