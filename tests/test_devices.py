"""``--device`` names: one check for every entry point, ``auto`` resolved, the machine named in reports."""

from __future__ import annotations

import os

import pytest
import torch

from saft_warp import devices


@pytest.mark.parametrize("name", ["auto", "cpu"])
def test_cpu_and_auto_are_always_valid(name):
    devices.check(name)


@pytest.mark.parametrize("name", ["gpu", "cuda0", "cuda:x", "CUDA:0", "", "tpu:1"])
def test_malformed_names_are_a_message_naming_the_flag_and_the_value(name):
    with pytest.raises(ValueError, match=f"--device must be cpu, cuda, cuda:N or auto, got '{name}'"):
        devices.check(name)


def test_a_cuda_device_past_the_last_one_is_refused():
    message = "CUDA is not available here" if not torch.cuda.is_available() else "CUDA device"
    with pytest.raises(ValueError, match=message):
        devices.check(f"cuda:{torch.cuda.device_count()}")


def test_auto_resolves_to_the_first_gpu_when_there_is_one_else_the_cpu():
    assert devices.resolve("auto") == ("cuda:0" if torch.cuda.is_available() else "cpu")
    assert devices.resolve("cpu") == "cpu"


def test_the_cpu_label_is_the_model_name_from_cpuinfo_and_the_core_count():
    label = devices.label("cpu")
    assert label.endswith(f"({os.cpu_count()} cores)")
    models = [line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")]
    if models:
        assert label.startswith(models[0])
