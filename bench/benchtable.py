"""The one header and table format of every bench's ``--markdown`` output.

A table of measured figures in the docs is pasted from a bench, never typed.  So that a reader
can tell when and where it was measured, each bench's ``--markdown`` output starts with one
header line (:func:`header`): the command that printed it, the date (UTC), the machine (cores,
CPU model, load average at the start), Python and the versions of the packages the figures
depend on.  Then come one or more Markdown tables (:func:`table`), each after a blank line.

Benches import this module by its plain name (``from benchtable import ...``): run as
``python bench/NAME.py``, the ``bench/`` folder is first on ``sys.path``.
"""

from __future__ import annotations

import datetime
import os
import platform
import sys
from collections.abc import Iterable, Sequence
from importlib import metadata
from pathlib import Path

#: Distributions whose versions the header names (those that are installed).
PACKAGES = (
    "numpy",
    "mujoco",
    "eclipse-zenoh",
    "pyserial",
    "python-can",
    "rerun-sdk",
)


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo``, else :func:`platform.processor`, else
    ``"unknown CPU"``."""
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def versions(packages: Iterable[str] = PACKAGES) -> str:
    """``"name X.Y, ..."`` of the installed ones of ``packages``, after Python's version."""
    parts = [f"Python {platform.python_version()}"]
    for name in packages:
        try:
            parts.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            continue
    return ", ".join(parts)


def header(argv: Sequence[str] | None = None) -> str:
    """The header line of a ``--markdown`` output: command, date (UTC), machine, versions.

    ``argv`` is the bench's command line (default ``sys.argv``); its first item is shown as
    ``bench/NAME.py``.  The load average is the machine's at the moment of the call: the
    benches run on a shared machine, and a figure taken under load reads slower.
    """
    args = list(sys.argv if argv is None else argv)
    script = f"bench/{Path(args[0]).name}" if args else "bench/?"
    # the environment it ran in: `./dev latest` runs the benches in .venv-latest
    venv = ".venv-latest" if Path(sys.prefix).name == ".venv-latest" else ".venv"
    command = " ".join([f"{venv}/bin/python", script, *args[1:]])
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    try:
        load = "/".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        load = "n/a"
    cores = os.cpu_count() or 0
    return (
        f"Printed by `{command}` on {now}; machine: {cores} cores ({cpu_model()}), "
        f"load average {load} (1/5/15 min) at the start; {versions()}."
    )


def table(head: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A Markdown table: ``head`` then one line per row (cells as ``str``; a ``|`` inside a
    cell is escaped).  Raises ``ValueError`` when a row's length differs from the head's."""

    def line(cells: Sequence[object]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    out = [line(head), "|" + "---|" * len(head)]
    for r in rows:
        if len(r) != len(head):
            raise ValueError(f"a row of {len(r)} cells under a head of {len(head)}: {r!r}")
        out.append(line(r))
    return "\n".join(out)


def print_markdown(
    first_line: str,
    tables: Sequence[tuple[Sequence[str], Sequence[Sequence[object]]]],
    notes: Sequence[str] = (),
) -> None:
    """Print ``first_line`` (the :func:`header` the bench took as it started), then each
    ``(head, rows)`` table and the ``notes`` (lines of prose under the tables), each block
    after a blank line."""
    blocks = [first_line, *(table(h, r) for h, r in tables)]
    if notes:
        blocks.append("\n".join(notes))
    print("\n\n".join(blocks), flush=True)
