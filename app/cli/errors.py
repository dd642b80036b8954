"""The command line's usage error, shared by ``app.cli.main`` and the modules it delegates to."""

from __future__ import annotations


class UsageError(Exception):
    """A problem with what the user asked for: reported in one line, exit code 2."""
