"""Whether a person can answer a question on this process's standard input.

A command that asks for a confirmation (``run``'s F/T tare, ``calibrate``) checks first: with
standard input closed, redirected from a file or a pipe (a service manager, a script, ``ssh``
without ``-t``) nobody sees the question, and ``input()`` fails with ``EOFError`` or
``RuntimeError: lost sys.stdin``.  Such a command refuses up front, in one line, before it
opens a port, and names the flag that answers the question on the command line.
"""

from __future__ import annotations

import sys

from robot_runtime.errors import ConfigError


def stdin_is_terminal() -> bool:
    """True when standard input is open and is a terminal."""
    stdin = sys.stdin
    if stdin is None:
        return False
    try:
        return bool(stdin.isatty())
    except (ValueError, OSError):  # closed, or its descriptor is gone
        return False


def require_terminal(
    question: str, remedy: str = "pass --yes to confirm it on the command line"
) -> None:
    """Refuse when nobody can answer ``question`` (e.g. ``"that the bar is unloaded"``).

    Raises:
        ConfigError: standard input is not a terminal; the message ends with ``remedy``
            (a usage error: exit status 2).
    """
    if not stdin_is_terminal():
        raise ConfigError(
            "standard input",
            "",
            None,
            f"not a terminal, so there is no one to confirm {question}: {remedy}",
        )
