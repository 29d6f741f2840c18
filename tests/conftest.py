"""Shared test set-up: everything runs on Warp's CPU device, quietly and deterministically."""

import os

os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")  # tests are CPU tests, also on a machine with a GPU

import pytest
import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no per-module compile chatter


@pytest.fixture(scope="module")
def one_torch_thread():
    """For modules of tiny-tensor runs (``pytestmark = pytest.mark.usefixtures("one_torch_thread")``): on a
    shared CPU one torch thread avoids the contention that makes each op milliseconds long."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
