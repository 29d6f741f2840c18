"""saft-warp: structure-aware fine-tuning of VLM reward models on Warp/Newton worlds."""

__version__ = "0.1.0"
