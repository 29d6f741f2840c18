"""Config dataclasses whose fields each carry a one-line doc, and command lines built from them.

A field made with :func:`setting` keeps its doc in ``dataclasses.fields(cfg)[i].metadata["doc"]``;
:func:`add_flags` turns every field of a config into a ``--kebab-case`` flag with that doc as its help, so
the dataclass is the one place a setting, its default and its meaning are written.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

_FLAG_TYPES = {"int": int, "float": float, "int | None": int, "float | None": float}


def setting(default: Any, doc: str, **flag: Any) -> Any:
    """A dataclass field with its one-line doc; ``flag`` holds extra ``add_argument`` keywords (``choices``)."""
    return dataclasses.field(default=default, metadata={"doc": doc, **flag})


def add_flags(parser: argparse.ArgumentParser, config_cls: type) -> argparse.ArgumentParser:
    """One flag per field of ``config_cls``: booleans are switches, numbers are typed, the rest strings."""
    for f in dataclasses.fields(config_cls):
        flag = "--" + f.name.replace("_", "-")
        extra = dict(f.metadata)
        doc = extra.pop("doc")
        if str(f.type) == "bool" or f.type is bool:
            parser.add_argument(flag, action="store_true", help=doc)
            continue
        parser.add_argument(flag, type=_FLAG_TYPES.get(str(f.type), str), default=f.default, help=doc, **extra)
    return parser
