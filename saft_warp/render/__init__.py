"""The tiled Warp rasteriser: every world of a Newton model, from every camera, in one pass, into torch tensors.

    from saft_warp.render import Camera, Renderer
    renderer = Renderer(model, 224, 224, cameras=[Camera.look_at(eye=(0, -3, 1), target=(0, 0, 0.5))])
    result = renderer.render(state)     # result.rgb uint8 (V, H, W, 3), result.pixels (V, 3, H, W) normalised

Modules: :mod:`~saft_warp.render.types` (cameras, props, settings, the result), :mod:`~saft_warp.render.meshes`
(tessellation of Newton shapes), :mod:`~saft_warp.render.renderer` (the renderer, which plans the kernels of
``saft_warp.kernels.raster``), :mod:`~saft_warp.render.scenes` (demo and benchmark scenes); the command line is
``python -m saft_warp.render`` (``__main__.py``).
"""

from saft_warp.render.renderer import Renderer, image_grid
from saft_warp.render.types import CLIP_MEAN, CLIP_STD, DEFAULT_BACKGROUND, Camera, Prop, RenderResult, RenderSettings

__all__ = ["CLIP_MEAN", "CLIP_STD", "DEFAULT_BACKGROUND", "Camera", "Prop", "RenderResult", "RenderSettings", "Renderer", "image_grid"]
