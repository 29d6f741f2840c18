"""Config dataclasses whose fields each carry a one-line doc and a range, and command lines built from them.

A field made with :func:`setting` keeps its doc in ``dataclasses.fields(cfg)[i].metadata["doc"]`` and, for
numbers, the range it must lie in; :func:`add_flags` turns every field of a config into a ``--kebab-case`` flag
with that doc as its help and a type that refuses non-finite or out-of-range values (exit status 2, one line),
and :func:`check_ranges` applies the same checks to a config built in code. The dataclass is the one place a
setting, its default, its range and its meaning are written.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

_NUMBER_TYPES = {"int": int, "float": float, "int | None": int, "float | None": float}


def setting(default: Any, doc: str, *, low: float | None = None, high: float | None = None,
            low_open: bool = False, high_open: bool = False, **flag: Any) -> Any:
    """A dataclass field with its one-line doc; numbers may carry a range ``[low, high]`` (``low_open`` /
    ``high_open`` exclude the ends); ``flag`` holds extra ``add_argument`` keywords (``choices``)."""
    meta = {"doc": doc, "range": (low, high, low_open, high_open), **flag}
    if isinstance(default, (dict, list, set)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def describe_range(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    """'a finite number > 0', 'an integer in [1, 10]'... (without the kind)."""
    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f"{'<' if high_open else '<='} {high:g}"
    return ""


def range_error(name: str, value: Any, kind: type, bounds: tuple) -> str | None:
    """Why ``value`` is no valid ``kind`` within ``bounds`` (None when it is)."""
    low, high, low_open, high_open = bounds
    what = "an integer" if kind is int else "a finite number"
    span = describe_range(low, high, low_open, high_open)
    wanted = f"{name} must be {what}{' ' + span if span else ''}, got {value!r}"
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        return wanted
    if kind is float and (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)):
        return wanted
    if low is not None and (value < low or (low_open and value == low)):
        return wanted
    if high is not None and (value > high or (high_open and value == high)):
        return wanted
    return None


def _flag_type(name: str, kind: type, bounds: tuple):
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            value = text
        problem = range_error(name, value, kind, bounds)
        if problem:
            raise argparse.ArgumentTypeError(problem.replace(f"{name} must", "must", 1))
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def add_flags(parser: argparse.ArgumentParser, config_cls: type) -> argparse.ArgumentParser:
    """One flag per field of ``config_cls``: booleans are switches, numbers are typed and range-checked, the
    rest strings."""
    for f in dataclasses.fields(config_cls):
        flag = "--" + f.name.replace("_", "-")
        extra = dict(f.metadata)
        doc = extra.pop("doc")
        bounds = extra.pop("range", (None, None, False, False))
        if str(f.type) == "bool" or f.type is bool:
            parser.add_argument(flag, action="store_true", help=doc)
            continue
        kind = _NUMBER_TYPES.get(str(f.type))
        default = f.default if f.default is not dataclasses.MISSING else None
        if kind is None:
            parser.add_argument(flag, default=default, help=doc, **extra)
        else:
            parser.add_argument(flag, type=_flag_type(flag, kind, bounds), default=default, help=doc, **extra)
    return parser


def check_ranges(cfg: Any) -> None:
    """A ValueError naming the first numeric field of ``cfg`` outside its declared range (or not finite)."""
    for f in dataclasses.fields(cfg):
        kind = _NUMBER_TYPES.get(str(f.type))
        value = getattr(cfg, f.name)
        if kind is None or value is None:
            continue
        problem = range_error("--" + f.name.replace("_", "-"), value, kind,
                              f.metadata.get("range", (None, None, False, False)))
        if problem:
            raise ValueError(problem)


class OneLineParser(argparse.ArgumentParser):
    """Command-line misuse: one line on stderr and exit status 2 (no usage dump)."""

    def error(self, message: str) -> None:
        self.exit(2, f"{self.prog}: error: {message.splitlines()[0] if message else 'bad usage'}\n")


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value
