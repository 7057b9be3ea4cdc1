"""Argument types for the CLI: each parses one value and names the range when it is out of it."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def int_in(lo: int, hi: int | None = None, what: str = "an integer") -> Callable[[str], int]:
    """An integer in [lo, hi] (hi None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from err
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}, got {value}" if hi is not None else f"must be >= {lo}, got {value}")
        return value

    return parse


def float_in(lo: float, hi: float = math.inf, what: str = "a number", *, lo_open: bool = False) -> Callable[[str], float]:
    """A finite number in [lo, hi] (or (lo, hi] with lo_open)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from err
        low_ok = value > lo if lo_open else value >= lo
        if not (math.isfinite(value) and low_ok and value <= hi):
            bounds = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
            raise argparse.ArgumentTypeError(f"must be {what} in {bounds}, got {text}")
        return value

    return parse


def hparam(text: str) -> tuple[str, int | float | bool | str]:
    """KEY=VALUE, the value a JSON number or boolean (else kept as text): a model hyperparameter."""
    import json

    key, sep, raw = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. dt_s=0.1), got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    if not isinstance(value, int | float | bool | str):
        raise argparse.ArgumentTypeError(f"{key}: expected a number, true/false or text, got {raw!r}")
    return key, value
