"""saft_warp.settings: config fields carry their doc, and the command line built from a config."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from saft_warp.rl.config import TrainConfig
from saft_warp.eval.runs import GtPolicyConfig
from saft_warp.eval.sets import EvalSetConfig
from saft_warp.settings import add_flags, setting
from saft_warp.vlm.tiny import TinyConfig
from saft_warp.tiny.trainer import TinyTrainConfig


@dataclasses.dataclass
class _Example:
    steps: int = setting(3, "optimizer steps")
    rate: float | None = setting(None, "learning rate (None: the default)")
    name: str = setting("a", "which one", choices=("a", "b"))
    fast: bool = setting(False, "skip the slow part")


def _parse(argv: list[str]) -> _Example:
    parser = add_flags(argparse.ArgumentParser(prog="example"), _Example)
    return _Example(**vars(parser.parse_args(argv)))


def test_flags_are_typed_switches_and_choices():
    assert _parse([]) == _Example()
    got = _parse(["--steps", "7", "--rate", "0.5", "--name", "b", "--fast"])
    assert got == _Example(steps=7, rate=0.5, name="b", fast=True)
    assert isinstance(got.steps, int) and isinstance(got.rate, float)


@pytest.mark.parametrize("argv", [["--steps", "x"], ["--name", "c"], ["--no-such-flag"]])
def test_misuse_exits_2(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        _parse(argv)
    assert stop.value.code == 2
    assert capsys.readouterr().err  # argparse names the problem


def test_help_is_the_doc():
    text = add_flags(argparse.ArgumentParser(prog="example"), _Example).format_help()
    for f in dataclasses.fields(_Example):
        assert "--" + f.name in text and f.metadata["doc"] in text


@pytest.mark.parametrize("config", [TrainConfig, TinyTrainConfig, TinyConfig, GtPolicyConfig, EvalSetConfig])
def test_every_config_field_has_a_doc(config):
    assert all(f.metadata.get("doc") for f in dataclasses.fields(config))
