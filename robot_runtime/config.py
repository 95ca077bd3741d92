"""TOML configuration loading: files found by name or path, values validated with named errors.

Every config file (robot description, controller parameters, scenario) is read through
:class:`Table`, whose getters check type, sign and finiteness and raise
:class:`~robot_runtime.errors.ConfigError` naming the file, the dotted key and the value.
Keys that are not read are reported by :meth:`Table.finish` as unknown, so a typo never passes
silently.

Names resolve to files under a ``configs`` folder, searched in this order: the folder given by
the ``ROBOT_RUNTIME_CONFIGS`` environment variable, ``./configs`` in the working directory, the
repository's ``configs`` beside the installed package, and the copy shipped inside the wheel.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from robot_runtime.errors import ConfigError, UnknownNameError

_PACKAGE_DIR = Path(__file__).resolve().parent


def config_roots() -> list[Path]:
    """Folders searched for named configs, highest precedence first."""
    roots: list[Path] = []
    env = os.environ.get("ROBOT_RUNTIME_CONFIGS")
    if env:
        roots.append(Path(env))
    roots.append(Path.cwd() / "configs")
    roots.append(_PACKAGE_DIR.parent / "configs")
    roots.append(_PACKAGE_DIR / "_configs")
    seen: list[Path] = []
    for root in roots:
        if root.is_dir() and root.resolve() not in [s.resolve() for s in seen]:
            seen.append(root)
    return seen


def available(kind: str) -> list[str]:
    """Names of the configs of one kind (``robots``, ``controllers``, ``scenarios``)."""
    names: set[str] = set()
    for root in config_roots():
        names.update(p.stem for p in (root / kind).glob("*.toml"))
    return sorted(names)


#: A config folder's kind in the singular, for messages (``hardware`` has no plural).
_SINGULAR = {"robots": "robot", "scenarios": "scenario", "controllers": "controller"}


def resolve(kind: str, name_or_path: str) -> Path:
    """Find a config file by name (``paper``) or by path (``my/scenario.toml``).

    Raises:
        UnknownNameError: nothing matches; the message lists the names that exist.
    """
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or os.sep in name_or_path or "/" in name_or_path:
        if candidate.is_file():
            return candidate
        raise UnknownNameError(name_or_path, "", None, f"no such {_SINGULAR.get(kind, kind)} file")
    for root in config_roots():
        path = root / kind / f"{name_or_path}.toml"
        if path.is_file():
            return path
    known = ", ".join(available(kind)) or "none"
    one = _SINGULAR.get(kind, kind)
    raise UnknownNameError(f"<{one} name>", "", name_or_path, f"unknown {one}; known: {known}")


def load_toml(path: Path) -> Table:
    """Parse a TOML file into a :class:`Table`.

    Raises:
        ConfigError: the file cannot be read or is not valid TOML (the parser's line and
            column are kept in the message).
    """
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(str(path), "", None, f"cannot read the file: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "", None, f"malformed TOML: {exc}") from exc
    return Table(data, str(path), "")


class Table:
    """A TOML table with validating getters; tracks which keys were read.

    Args:
        data: the parsed table.
        path: file it came from (for messages).
        prefix: dotted key of this table inside the file (empty at the top).
    """

    def __init__(self, data: dict[str, Any], path: str, prefix: str) -> None:
        self._data = data
        self.path = path
        self.prefix = prefix
        self._used: set[str] = set()
        self._children: list[Table] = []

    def key(self, name: str) -> str:
        """The dotted key of ``name`` in this table."""
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str, value: object, reason: str) -> ConfigError:
        """A :class:`ConfigError` for key ``name`` of this table."""
        return ConfigError(self.path, self.key(name), value, reason)

    def has(self, name: str) -> bool:
        """Whether the key is present."""
        return name in self._data

    def _raw(self, name: str, default: object) -> object:
        self._used.add(name)
        if name in self._data:
            return self._data[name]
        if default is _REQUIRED:
            raise self.error(name, None, "missing (required)")
        return default

    def number(
        self,
        name: str,
        default: object = None,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        lo: float | None = None,
        hi: float | None = None,
    ) -> float:
        """A finite number; ``default=None`` means required.

        Raises:
            ConfigError: missing, not a number, not finite, or out of the stated bounds.
        """
        raw = self._raw(name, _REQUIRED if default is None else default)
        return self._check_number(name, raw, positive, nonnegative, lo, hi)

    def _check_number(
        self,
        name: str,
        raw: object,
        positive: bool,
        nonnegative: bool,
        lo: float | None,
        hi: float | None,
    ) -> float:
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            raise self.error(name, raw, "must be a number")
        value = float(raw)
        if not math.isfinite(value):
            raise self.error(name, raw, "must be finite")
        if positive and value <= 0.0:
            raise self.error(name, raw, "must be > 0")
        if nonnegative and value < 0.0:
            raise self.error(name, raw, "must be >= 0")
        if lo is not None and value < lo:
            raise self.error(name, raw, f"must be >= {lo}")
        if hi is not None and value > hi:
            raise self.error(name, raw, f"must be <= {hi}")
        return value

    def integer(self, name: str, default: int | None = None, *, lo: int | None = None) -> int:
        """An integer; ``default=None`` means required."""
        raw = self._raw(name, _REQUIRED if default is None else default)
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise self.error(name, raw, "must be an integer")
        if lo is not None and raw < lo:
            raise self.error(name, raw, f"must be >= {lo}")
        return raw

    def text(self, name: str, default: str | None = None, *, choices: Sequence[str] = ()) -> str:
        """A string, optionally one of ``choices``."""
        raw = self._raw(name, _REQUIRED if default is None else default)
        if not isinstance(raw, str):
            raise self.error(name, raw, "must be a string")
        if choices and raw not in choices:
            raise self.error(name, raw, "must be one of " + ", ".join(choices))
        return raw

    def flag(self, name: str, default: bool | None = None) -> bool:
        """A boolean."""
        raw = self._raw(name, _REQUIRED if default is None else default)
        if not isinstance(raw, bool):
            raise self.error(name, raw, "must be true or false")
        return raw

    def vector(
        self,
        name: str,
        length: int,
        default: Sequence[float] | None = None,
        *,
        nonnegative: bool = False,
        positive: bool = False,
    ) -> tuple[float, ...]:
        """A list of ``length`` finite numbers; a single number is broadcast."""
        raw = self._raw(name, _REQUIRED if default is None else list(default))
        if isinstance(raw, int | float) and not isinstance(raw, bool):
            raw = [raw] * length
        if not isinstance(raw, list) or len(raw) != length:
            raise self.error(name, raw, f"must be a list of {length} numbers")
        return tuple(
            self._check_number(f"{name}[{i}]", v, positive, nonnegative, None, None)
            for i, v in enumerate(raw)
        )

    def table(self, name: str, *, required: bool = True) -> Table:
        """A sub-table; an absent optional one reads as empty."""
        raw = self._raw(name, _REQUIRED if required else {})
        if not isinstance(raw, dict):
            raise self.error(name, raw, "must be a table")
        child = Table(raw, self.path, self.key(name))
        self._children.append(child)
        return child

    def detached(self, name: str) -> Table | None:
        """A sub-table validated later by another layer (its owner calls :meth:`finish`);
        ``None`` when absent."""
        raw = self._raw(name, None)
        if raw is None:
            return None
        if not isinstance(raw, dict):
            raise self.error(name, raw, "must be a table")
        return Table(raw, self.path, self.key(name))

    def tables(self, name: str) -> Iterator[Table]:
        """An array of tables (``[[name]]``)."""
        raw = self._raw(name, _REQUIRED)
        if not isinstance(raw, list) or not all(isinstance(t, dict) for t in raw):
            raise self.error(name, None, "must be an array of tables ([[...]])")
        for i, item in enumerate(raw):
            child = Table(item, self.path, f"{self.key(name)}[{i}]")
            self._children.append(child)
            yield child

    def finish(self) -> None:
        """Raise on keys present in the file that nothing read (typos, stale options)."""
        for name in self._data:
            if name not in self._used:
                raise self.error(name, self._data[name], "unknown key")
        for child in self._children:
            child.finish()


_REQUIRED = object()
