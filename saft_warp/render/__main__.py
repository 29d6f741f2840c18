"""Command line of the renderer: every world of a scene or a task, rendered into one PNG grid.

    python -m saft_warp.render --scene demo --num-envs 16 --width 224 --height 224 --out grid.png
    saft-render --scene reach --num-envs 4 --out reach.png
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

import imageio.v3 as iio

from saft_warp import devices, envs
from saft_warp.render import Renderer, image_grid, scenes
from saft_warp.render.renderer import MAX_SIZE, MIN_SIZE
from saft_warp.settings import OneLineParser, positive_int


def build_parser() -> OneLineParser:
    names = sorted(scenes.SCENES) + list(envs.tasks())
    parser = OneLineParser(prog="python -m saft_warp.render",
                           description="Render every world of a scene (or a task's worlds at reset, from its own "
                                       "camera) into one PNG grid.")
    parser.add_argument("--scene", default="demo", choices=names, metavar="NAME",
                        help=f"scene or task: {', '.join(names)}")
    parser.add_argument("--num-envs", type=positive_int, default=16, help="number of worlds")
    parser.add_argument("--width", type=positive_int, default=224, help=f"image width [px], {MIN_SIZE}-{MAX_SIZE}")
    parser.add_argument("--height", type=positive_int, default=224, help=f"image height [px], {MIN_SIZE}-{MAX_SIZE}")
    parser.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (CUDA when present)")
    parser.add_argument("--out", default="grid.png", help="output PNG (its folder must exist)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        device = devices.resolve(args.device)
    except ValueError as err:
        parser.error(str(err))
    for name in ("width", "height"):
        if not MIN_SIZE <= getattr(args, name) <= MAX_SIZE:
            parser.error(f"--{name} must lie in [{MIN_SIZE}, {MAX_SIZE}], got {getattr(args, name)}")
    out = Path(args.out)
    if out.is_dir():
        parser.error(f"--out {out} is a folder; give a file name such as {out / 'grid.png'}")
    if not out.parent.is_dir():
        parser.error(f"--out {out}: the folder {out.parent} does not exist")
    if out.suffix.lower() != ".png":
        parser.error(f"--out {out}: must end in .png")
    try:
        if args.scene in envs.tasks():
            env = envs.make(args.scene, args.num_envs, device=device, image_size=(args.height, args.width))
            result, views = env.render(), args.num_envs
        else:
            scene = scenes.build_scene(args.scene, args.num_envs, device=device)
            renderer = Renderer(scene.model, args.width, args.height, cameras=scene.cameras, props=scene.props)
            result, views = renderer.render(scene.state), renderer.num_views
    except (ValueError, TypeError) as err:
        parser.error(str(err))
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp{out.suffix}")
    iio.imwrite(tmp, image_grid(result.rgb))
    os.replace(tmp, out)
    print(f"wrote {out}: {views} views of {args.width}x{args.height} ({args.scene})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
