"""requirements.lock agrees with pyproject.toml, and a locked test run runs on the locked set."""

from __future__ import annotations

import os
import re
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)\s*(?:;\s*([^\\]+?))?\s*\\?$")


def _locked() -> dict[str, list[tuple[Version, str | None]]]:
    """Name -> the (version, marker) pins of the lock; a name may be pinned per Python version."""
    pins: dict[str, list[tuple[Version, str | None]]] = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        m = _PIN.match(line)
        if m:
            name, version, marker = m.groups()
            pins.setdefault(canonicalize_name(name), []).append((Version(version), marker))
    return pins


def _direct() -> list[Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    return [
        Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["dev"]
    ]


def test_every_direct_dependency_is_locked_within_its_range() -> None:
    pins = _locked()
    for req in _direct():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is in pyproject.toml but not in requirements.lock"
        for version, _marker in pins[name]:
            assert req.specifier.contains(version, prereleases=True), (
                f"requirements.lock pins {req.name}=={version}, outside pyproject.toml's {req}"
            )


def test_every_direct_dependency_has_an_upper_bound() -> None:
    # The ranges say which majors are tested: an open range would let `./dev latest` wander.
    for req in _direct():
        if "==" in str(req.specifier):
            continue
        assert any(s.operator in ("<", "<=", "~=") for s in req.specifier), (
            f"{req} in pyproject.toml has no upper bound on the majors the suite was run on"
        )


def test_every_pin_is_hash_checked() -> None:
    text = (REPO / "requirements.lock").read_text()
    blocks = re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 2)[2])
    for block in blocks:
        if _PIN.match(block.splitlines()[0]):
            assert "--hash=sha256:" in block, f"no hash for {block.splitlines()[0]}"


def test_a_locked_run_runs_on_the_locked_versions() -> None:
    if os.environ.get("DEV_DEPS", "locked") == "latest":
        return  # `./dev latest test`: the newest allowed versions, on purpose
    mismatched = []
    for name, pins in _locked().items():
        wanted = [v for v, marker in pins if marker is None or Marker(marker).evaluate()]
        if not wanted:
            continue
        try:
            have = Version(metadata.version(name))
        except metadata.PackageNotFoundError:
            mismatched.append(f"{name}: locked {wanted[0]}, not installed")
            continue
        if have not in wanted:
            mismatched.append(f"{name}: locked {wanted[0]}, installed {have}")
    assert not mismatched, "the venv is not the locked set (run ./dev): " + "; ".join(mismatched)
