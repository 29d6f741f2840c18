"""saft-warp: structure-aware fine-tuning of VLM reward models on Warp/Newton worlds."""

from saft_warp._compat import prefer_installed_kernels

prefer_installed_kernels()  # before anything imports transformers (see _compat.py)

__version__ = "0.1.0"
