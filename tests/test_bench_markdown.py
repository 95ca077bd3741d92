"""Each bench behind a table of the docs prints, with ``--markdown``, the header line (command,
date, machine, versions) and Markdown tables that parse: the docs' tables are pasted from
these, never typed.  The benches run with their smallest options here; their figures are not
checked (the machine is shared), their shape is."""

from __future__ import annotations

import importlib.util
import os
import platform
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"

#: (bench, its quickest options, a cell the first table's head must hold)
QUICK = [
    ("sessions.py", ["--scenario", "stand", "--duration", "0.5"], "CoP in DS"),
    ("paper_variants.py", ["--only", "baseline", "--duration", "4"], "SS ZMP err mm"),
    (
        "push_envelope.py",
        [
            "--random", "1", "--tolerance", "1", "--max", "0.1",
            "--steady-seconds", "1.5", "--random-seconds", "1.5",
        ],
        "envelope N",
    ),
    ("controller_tick.py", ["--repeat", "1", "--duration", "0.5"], "p99 us"),
    ("bus_cycle_can.py", ["--cycles", "10", "--repeat", "1"], "median cycle"),
    ("bus_cycle.py", ["--cycles", "10", "--repeat", "1", "--no-can", "--no-pin"], "placement"),
    ("emulated_physics.py", ["--periods", "10", "--repeat", "1"], "CPU ms"),
    ("link.py", ["--count", "10", "--warmup", "2", "--no-split"], "p50 ms"),
    ("operator_run.py", ["--seconds", "0.5", "--events", "2", "--no-peer"], "Hz"),
    # as root (network namespaces), as the netlab tests: one short run of a diagnostic row
    ("link_impair.py", ["--seconds", "3", "--seeds", "1", "--rows", "loss2"], "e-stops"),
]  # fmt: skip

HEADER = re.compile(
    r"^Printed by `\.venv(?:-latest)?/bin/python bench/(?P<bench>[\w.]+\.py)(?P<args>[^`]*)` on "
    r"(?P<date>\d{4}-\d\d-\d\d \d\d:\d\d UTC); machine: (?P<cores>\d+) cores \((?P<cpu>[^)]+)\), "
    r"load average [\d./na]+ \(1/5/15 min\) at the start; Python (?P<python>[\d.]+)"
)


def parse_tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """The Markdown tables of ``text``: (head cells, body rows), each table a run of lines
    starting with ``|`` whose second line is the ``|---|`` separator.  A malformed table
    (no separator, a row with another cell count) fails the test."""

    def cells(line: str) -> list[str]:
        assert line.startswith("|") and line.endswith("|"), line
        inner = line[1:-1].replace("\\|", "\x00")
        return [c.strip().replace("\x00", "|") for c in inner.split("|")]

    tables = []
    block: list[str] = []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            block.append(line)
            continue
        if block:
            head = cells(block[0])
            assert len(block) >= 3, f"a table without a body: {block}"
            assert re.fullmatch(r"\|(---\|)+", block[1]), f"no separator line: {block[1]!r}"
            assert block[1].count("---") == len(head), block[:2]
            body = [cells(b) for b in block[2:]]
            for row in body:
                assert len(row) == len(head), f"{row} under {head}"
            tables.append((head, body))
            block = []
    return tables


def _bench_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


@pytest.mark.slow
@pytest.mark.parametrize(("bench", "options", "column"), QUICK, ids=[q[0] for q in QUICK])
def test_markdown_output_is_a_header_line_and_tables(
    bench: str, options: list[str], column: str
) -> None:
    argv = [sys.executable, str(BENCH / bench), *options, "--markdown"]
    done = subprocess.run(
        argv, cwd=ROOT, env=_bench_env(), capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    m = HEADER.match(lines[0])
    assert m is not None, f"not the header line: {lines[0]!r}"
    assert m["bench"] == bench
    assert m["args"].split() == [*options, "--markdown"]
    assert int(m["cores"]) == os.cpu_count()
    assert m["python"] == platform.python_version()
    assert "numpy " in lines[0]
    assert lines[1] == "", "a blank line after the header line"
    tables = parse_tables(done.stdout)
    assert tables, done.stdout
    head, body = tables[0]
    assert column in head, head
    assert body and all(any(c not in ("", "-") for c in row[1:]) for row in body), body


def _benchtable() -> ModuleType:
    spec = importlib.util.spec_from_file_location("benchtable", BENCH / "benchtable.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_table_escapes_pipes_and_refuses_ragged_rows() -> None:
    bt = _benchtable()
    text = bt.table(("a", "b|c"), [(1, "x|y"), ("2", 3.5)])
    assert parse_tables(text) == [(["a", "b|c"], [["1", "x|y"], ["2", "3.5"]])]
    with pytest.raises(ValueError, match="2 cells under a head of 3"):
        bt.table(("a", "b", "c"), [(1, 2)])


def test_header_names_the_command_and_the_machine() -> None:
    bt = _benchtable()
    line = bt.header(["/somewhere/bench/link.py", "--count", "5"])
    m = HEADER.match(line)
    assert m is not None, line
    assert (m["bench"], m["args"]) == ("link.py", " --count 5")
    assert m["cpu"] == bt.cpu_model() != ""
    assert f"numpy {np_version()}" in line


def np_version() -> str:
    from importlib import metadata

    return metadata.version("numpy")
