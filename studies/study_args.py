"""Argument types of the studies' command lines: counts, seeds and sigmas checked on parsing, so a
nonsense value is refused with argparse's usage message (exit 2) instead of running."""

from __future__ import annotations

import argparse

__all__ = ["count", "count0", "seed", "positive"]


def _integer_at_least(text: str, minimum: int, what: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < minimum:
        raise argparse.ArgumentTypeError(f"must be {what}, got {v}")
    return v


def count(text: str) -> int:
    """An integer >= 1 (points, trials, repeats)."""
    return _integer_at_least(text, 1, "at least 1")


def count0(text: str) -> int:
    """An integer >= 0 (0 = off)."""
    return _integer_at_least(text, 0, "0 (off) or more")


def seed(text: str) -> int:
    """A random seed: an integer >= 0 (numpy's generators take no negative seed)."""
    return _integer_at_least(text, 0, "0 or more (a random seed)")


def positive(text: str) -> float:
    """A finite number > 0 (sigmas in pixels)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (0 < v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return v
