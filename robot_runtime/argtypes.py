"""Argument types of the command lines (``argparse`` ``type=``): one clear message each.

Every command (``robot-runtime``, ``body``, ``brain``, ``dashboard``, ``record``) parses its
numbers with these, so a bad value reads the same everywhere.
"""

from __future__ import annotations

import argparse
import math


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive(text: str) -> float:
    """A finite number > 0."""
    value = _number(text)
    if not math.isfinite(value) or value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text)
    if not math.isfinite(value) or value < 0.0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


def duration(text: str) -> float:
    """A finite number of seconds > 0."""
    value = _number(text)
    if not math.isfinite(value) or value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value


def positive_ms(text: str) -> float:
    """A finite number of milliseconds > 0 (below 10^7: under three hours)."""
    value = _number(text)
    if not (value > 0.0 and value < 1e7):
        raise argparse.ArgumentTypeError(f"must be > 0 and finite (ms), got {text!r}")
    return value
