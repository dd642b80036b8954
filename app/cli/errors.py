"""The command line's errors and exit codes, shared by ``app.cli.main`` and the modules it delegates to."""

from __future__ import annotations


class UsageError(Exception):
    """A problem with what the user asked for: reported in one line, exit code 2."""


class RunFailed(Exception):
    """The run could not go on (e.g. the decoder diverged): one line, exit code 1, old outputs kept."""


EXIT_USAGE = 2
"""A usage error: one line, nothing written."""
EXIT_FAILED = 1
"""An output could not be written (full disk...) or no viewer answered: one line, the old files kept."""
