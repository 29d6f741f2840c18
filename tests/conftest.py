"""Shared test set-up: everything runs on Warp's CPU device, quietly and deterministically."""

import os

os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")  # tests are CPU tests, also on a machine with a GPU

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no per-module compile chatter
