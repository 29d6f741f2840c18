"""Warp kernels of saft-warp (rasteriser, augmentations, task dynamics). Imported as saft_warp.kernels."""
