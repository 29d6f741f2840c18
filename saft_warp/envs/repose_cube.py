"""ReposeCube's cube alone: orientations uniform over SO(3), the pink face's angle from up, and the cube rendered
by the task's top camera at chosen orientations (ReposeCube's EPIC set: 10,000 random rotations, paper A.5).
"""

from __future__ import annotations


import newton
import torch
import warp as wp

from saft_warp.envs.repose import (
    ReposeConfig,
    load_mjcf,
    short_label,
    down_camera,
    ground_truth,
    rest_position,
)
from saft_warp.render import Renderer, RenderSettings


def random_orientations(count: int, seed: int = 0, device: str | torch.device = "cpu") -> torch.Tensor:
    """``count`` orientations uniform over SO(3), (count, 4) float32 (x, y, z, w): normalised 4-d Gaussians."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"count must be an integer >= 1, got {count!r}")
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    q = torch.randn((count, 4), generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    return q.to(device=device, dtype=torch.float32)


def pink_up_angle(quats: torch.Tensor, pink_normal=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """dtheta of cube orientations (N, 4) (x, y, z, w): the angle of the rotated pink normal from up, (N,)."""
    q = quats / quats.norm(dim=1, keepdim=True)
    n = torch.as_tensor(pink_normal, dtype=q.dtype, device=q.device)
    n = n / n.norm()
    xyz, w = q[:, :3], q[:, 3:4]
    t = 2.0 * torch.cross(xyz, n.expand_as(xyz), dim=1)
    rotated = n + w * t + torch.cross(xyz, t, dim=1)
    return torch.acos(rotated[:, 2].clamp(-1.0, 1.0))


def ground_truth_of_orientations(cfg: ReposeConfig, quats: torch.Tensor) -> torch.Tensor:
    """The task's ground truth at cube orientations (k, 4): 1 / (dtheta + reward_offset), (k,)."""
    return ground_truth(cfg, pink_up_angle(quats, cfg.pink_normal))


class CubeScene:
    """The cube alone, ``batch`` copies seen by the task's top camera (same framing, light and background), for
    rendering chosen orientations: ReposeCube's EPIC set of random rotations (paper A.5).

        scene = CubeScene(batch=500, device="cuda:0", image_size=(224, 224))
        for chunk in random_orientations(10_000).split(500):
            pixels = scene.render(chunk).pixels            # (len(chunk), 3, H, W)
            gt = scene.gt_reward(chunk)                    # 1 / (dtheta + 0.1)
    """

    def __init__(self, batch: int, device: str = "cuda:0", image_size: tuple[int, int] = (224, 224),
                 cfg: ReposeConfig | None = None, normalization: tuple | None = None):

        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
        self.cfg = cfg = cfg if cfg is not None else ReposeConfig()
        if not isinstance(cfg, ReposeConfig):
            raise TypeError(f"cfg must be a ReposeConfig, got {type(cfg).__name__}")
        try:
            self.wp_device = wp.get_device(device)
        except (RuntimeError, ValueError) as err:
            raise ValueError(f"unknown or unavailable device {device!r}: {err}") from None
        self.device = wp.device_to_torch(self.wp_device)
        self.batch = batch
        cube = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        load_mjcf(cube, cfg.cube_asset)
        bodies = [short_label(label) for label in cube.body_label]
        if bodies != [cfg.cube_body]:
            raise ValueError(f"cube asset {cfg.cube_asset} must hold the one body {cfg.cube_body!r}, has {bodies}")
        scene = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        scene.replicate(cube, batch)
        self.model = scene.finalize(device=self.wp_device)
        self.state = self.model.state()
        self._rest = rest_position(cfg)
        self._body_q = wp.to_torch(self.state.body_q).view(batch, 7)
        self._body_q[:, 0:3] = torch.as_tensor(self._rest, dtype=torch.float32, device=self.device)
        height, width = (int(s) for s in image_size)
        with wp.ScopedDevice(self.wp_device):
            self.renderer = Renderer(
                self.model, width, height, cameras=[down_camera(self._rest, cfg.camera_distance, cfg.camera_fov)],
                background=cfg.background, light_direction=cfg.light_direction, ambient=cfg.ambient,
                settings=RenderSettings(graph=self.wp_device.is_cuda),
                **({"mean": normalization[0], "std": normalization[1]} if normalization else {}),
            )

    def _check(self, quats: torch.Tensor) -> torch.Tensor:
        if not isinstance(quats, torch.Tensor):
            raise TypeError(f"quats must be a torch.Tensor, got {type(quats).__name__}")
        if quats.ndim != 2 or quats.shape[1] != 4 or not 1 <= quats.shape[0] <= self.batch:
            raise ValueError(f"quats must have shape (k, 4) with 1 <= k <= {self.batch}, got {tuple(quats.shape)}")
        if not quats.dtype.is_floating_point:
            raise TypeError(f"quats must be a floating-point tensor, got {quats.dtype}")
        quats = quats.to(self.device, torch.float32)
        norm = quats.norm(dim=1, keepdim=True)
        if not bool(torch.isfinite(quats).all()) or bool((norm < 1e-6).any()):
            raise ValueError("quats must be finite, non-zero quaternions")
        return quats / norm

    def render(self, quats: torch.Tensor):
        """Render the cube at orientations (k, 4) (x, y, z, w), k <= batch; views k.. keep their last pose. Returns
        the renderer's ``RenderResult`` (reused buffers; the first k views are these orientations)."""
        quats = self._check(quats)
        with wp.ScopedDevice(self.wp_device):
            self._body_q[: quats.shape[0], 3:7] = quats
            return self.renderer.render(self.state)

    def gt_reward(self, quats: torch.Tensor) -> torch.Tensor:
        """The task's ground truth at orientations (k, 4): 1 / (dtheta + reward_offset), (k,)."""
        quats = self._check(quats)
        return ground_truth_of_orientations(self.cfg, quats)
