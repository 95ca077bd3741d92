"""The command line: ``sim`` writes summary.json, the trace and the plots; ``configs`` lists."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from robot_runtime.cli import main
from robot_runtime.runner import TRACE_COLUMNS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PLOTS = ("fig6.png", "fig6a.png", "fig6b.png", "fig6c.png")
SUMMARY_KEYS = {
    "robot",
    "scenario",
    "duration_s",
    "control_dt_s",
    "steps",
    "step_count",
    "mean_tip_velocity_mps",
    "mean_shoulder_velocity_mps",
    "tip_error_max_m",
    "tip_error_max_after_3s_m",
    "manipulability_norm",
    "stability_margin_m",
    "zmp_static_inside_fraction",
    "zmp_dynamic_inside_fraction",
    "zmp_dynamic_min_margin_m",
    "fell",
    "tick_compute_us",
    "wall_s",
}


@pytest.fixture(scope="module")
def sim_out(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path]:
    out = tmp_path_factory.mktemp("sim")
    code = main(["sim", "--scenario", "paper", "--duration", "8", "--out", str(out)])
    return code, out


@pytest.fixture(scope="module")
def summary(sim_out: tuple[int, Path]) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((sim_out[1] / "summary.json").read_text())
    return data


def test_sim_succeeds(sim_out: tuple[int, Path]) -> None:
    assert sim_out[0] == 0


def test_summary_has_every_key(summary: dict[str, Any]) -> None:
    assert summary.keys() >= SUMMARY_KEYS, SUMMARY_KEYS - summary.keys()
    assert summary["robot"] == "paper_humanoid"
    assert summary["scenario"] == "paper"
    assert summary["duration_s"] == 8.0
    assert summary["control_dt_s"] == pytest.approx(1e-3)
    assert summary["fell"] is False
    assert isinstance(summary["wall_s"], float) and summary["wall_s"] > 0.0


def test_summary_steps(summary: dict[str, Any]) -> None:
    steps = summary["steps"]
    assert isinstance(steps, list) and steps  # the first step starts at about 0.5 s
    assert summary["step_count"] == len(steps)
    for step in steps:
        assert set(step) == {"start_s", "end_s", "direction", "landing_x_m"}
        assert step["direction"] in ("forward", "backward")
        assert 0.0 <= step["start_s"] < 8.0
        assert step["end_s"] is None or step["start_s"] < step["end_s"] <= 8.0
    assert steps[0]["direction"] == "forward"


def test_summary_nested_statistics(summary: dict[str, Any]) -> None:
    for key in ("manipulability_norm", "stability_margin_m"):
        block = summary[key]
        assert set(block) >= {"double_support", "step"}
        for part in ("double_support", "step"):
            assert set(block[part]) == {"min", "mean"}
            assert block[part]["min"] <= block[part]["mean"]
    assert 0.0 < summary["manipulability_norm"]["double_support"]["min"] <= 1.0
    tick = summary["tick_compute_us"]
    assert set(tick) == {"median", "p99"}
    assert 0.0 < tick["median"] <= tick["p99"]
    assert summary["zmp_dynamic_min_margin_m"] > 0.0
    assert summary["zmp_static_inside_fraction"] == summary["zmp_dynamic_inside_fraction"] == 1.0


def test_trace_npz(sim_out: tuple[int, Path]) -> None:
    with np.load(sim_out[1] / "trace.npz") as trace:
        names = set(trace.files)
        assert set(TRACE_COLUMNS) | {"zmp_dynamic_x"} <= names
        t = trace["t"]
        assert t.shape == (8000,)
        np.testing.assert_allclose(t, np.arange(8000) * 1e-3, atol=1e-12)
        for name in names:
            assert trace[name].shape == (8000,), name
        # the ZMP with inertia is post-processed from the run: finite and near the static one
        dyn, static = trace["zmp_dynamic_x"], trace["zmp_static_x"]
        assert np.all(np.isfinite(dyn))
        assert np.abs(dyn - static).max() < 0.1


def test_plots_are_pngs(sim_out: tuple[int, Path]) -> None:
    for name in PLOTS:
        data = (sim_out[1] / name).read_bytes()
        assert data[:8] == PNG_SIGNATURE, name
        assert len(data) > 10_000, name


def test_trace_csv_without_plots(tmp_path: Path) -> None:
    code = main(
        [
            "sim",
            "--scenario",
            "paper",
            "--duration",
            "1",
            "--out",
            str(tmp_path),
            "--trace-format",
            "csv",
            "--no-plots",
            "--quiet",
        ]
    )
    assert code == 0
    lines = (tmp_path / "trace.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[: len(TRACE_COLUMNS)] == list(TRACE_COLUMNS)
    assert "zmp_dynamic_x" in header
    assert len(lines) == 1 + 1000
    first = [float(v) for v in lines[1].split(",")]
    assert len(first) == len(header)
    assert first[header.index("t")] == 0.0
    assert not (tmp_path / "trace.npz").exists()
    assert not list(tmp_path.glob("*.png"))
    assert (tmp_path / "summary.json").exists()


def test_no_plots_writes_no_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["sim", "--scenario", "paper_stand", "--duration", "1", "--out", str(tmp_path)]
    code = main([*args, "--no-plots"])
    assert code == 0
    assert (tmp_path / "trace.npz").exists()
    assert not list(tmp_path.glob("*.png"))
    out = capsys.readouterr().out
    assert "paper_stand" in out  # the text summary (not --quiet)


def test_configs_lists_everything(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["configs"]) == 0
    out = capsys.readouterr().out
    assert "paper_humanoid" in out
    assert "paper_table2" in out
    for name in ("paper", "paper_backward", "paper_stand", "paper_pull_forward"):
        assert name in out


def test_zenoh_certs_command_writes_a_set_and_refuses_every_interface(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["zenoh-certs", "--out", str(tmp_path / "set"), "--address", "127.0.0.1"]) == 0
    assert {"ca.pem", "body.json5", "brain.json5", "dashboard.json5"} <= {
        p.name for p in (tmp_path / "set").iterdir()
    }
    assert main(["zenoh-certs", "--out", str(tmp_path / "bad"), "--address", "0.0.0.0"]) == 2
    assert "0.0.0.0" in capsys.readouterr().err
