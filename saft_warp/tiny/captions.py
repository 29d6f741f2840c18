"""Captions for ``saft-tiny``'s training images, generated from the true state through templates.

Each task describes the quantity its prompts talk about in graded steps: CartPole the pole's angle (and where the
cart is), MountainCar the car's position against the flag, Reach the distance (and direction) between the red
and the blue marker, ReposeCube the pink face's angle from up and which face is on top. A
state falls into one *group* (a grade, with a side or direction where the image shows one); each group holds a
few caption templates, and a training image gets one of its group's captions drawn at random. The task's exact
goal prompt is among the captions of the goal group (weighted up), and its exact baseline prompt among the
captions of every group, since it describes every state.

Everything per image runs on the device: the quantities are read from the env's views, graded with
``torch.bucketize`` and turned into caption indices by a table lookup; the caption strings themselves are
tokenised once (:attr:`CaptionVocabulary.captions`). Grading can add a little noise to the quantity
(``noise=1``), so that images near a grade boundary get either neighbour's captions: the text embeddings of
neighbouring grades then end up close, which is what makes the goal prompt's similarity fall off gradually.

    vocab = CaptionVocabulary(["cartpole", "mountaincar"], device="cuda:0")
    groups = vocab.describer("cartpole").groups(env, noise=1.0, generator=gen)   # (num_envs,) int64
    ids = vocab.draw(groups, generator=gen)                                       # (num_envs,) caption indices
    [vocab.captions[i] for i in ids.tolist()]
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from saft_warp import envs

__all__ = [
    "CaptionVocabulary",
    "TaskCaptions",
    "caption_task",
    "captioned_tasks",
    "cartpole_captions",
    "mountaincar_captions",
    "reach_captions",
    "repose_captions",
    "repose_groups",
]

SIDES = ("left", "right")
DIRECTIONS = ("above", "below", "left of", "right of")


@dataclass
class TaskCaptions:
    """One task's caption groups and how a state is graded into them."""

    task: str
    """Task name (``saft_warp.envs.tasks()``)."""
    group_names: tuple[str, ...]
    """Short name of each group, e.g. ``upright/middle``."""
    group_captions: tuple[tuple[str, ...], ...]
    """Caption templates of each group (repeats weight a caption up)."""
    quantity_name: str
    """What the groups grade, for reports (e.g. ``pole angle from upright [deg]``)."""
    grade: Callable[[Any, float, torch.Generator | None], torch.Tensor]
    """``grade(env, noise, generator)`` -> (num_envs,) int64 group of each world's current state."""
    goal_groups: tuple[int, ...] = (0,)
    """The groups of goal states: the only ones whose captions include the goal prompt."""

    def groups(self, env: Any, noise: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
        """(num_envs,) int64 group index of every world's current state, on the env's device."""
        if not math.isfinite(float(noise)) or noise < 0:
            raise ValueError(f"noise must be a finite number >= 0, got {noise!r}")
        return self.grade(env, float(noise), generator)


def _noise(like: torch.Tensor, scale: float, generator: torch.Generator | None) -> torch.Tensor:
    if scale == 0.0:
        return torch.zeros_like(like)
    return torch.randn(like.shape, generator=generator, device=like.device, dtype=like.dtype) * scale


def _edges(values: Sequence[float], like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(values, dtype=like.dtype, device=like.device)


# ---------------------------------------------------------------------------------------------------------------
# CartPole: pole angle from upright (side: which way it leans), cart position on the rail
# ---------------------------------------------------------------------------------------------------------------
_POLE_GRADES_DEG = (6.0, 20.0, 45.0, 75.0, 105.0, 150.0)
_POLE_NOISE_DEG = 3.0
_CART_EDGES = (-1.0, 1.0)
_CART_NOISE = 0.1
_CART_PLACES = ("on the left of the rail", "in the middle of the rail", "on the right of the rail")


def _pole_phrases(grade: int, side: str) -> tuple[str, ...]:
    return {
        1: (f"the pole leans slightly to the {side}", f"the pole is almost upright, tilted a little to the {side}",
            f"a nearly vertical pole leaning {side} on the cart"),
        2: (f"the pole is tilted to the {side}", f"the pole leans clearly to the {side}",
            f"a pole tilted {side} on top of the cart"),
        3: (f"the pole leans far to the {side}", f"the pole is falling over to the {side}",
            f"a strongly tilted pole leaning {side}"),
        4: (f"the pole is horizontal, pointing {side}", f"the pole lies sideways to the {side}",
            f"a horizontal pole sticking out to the {side}"),
        5: (f"the pole hangs down, swung to the {side}", f"the pole points down and to the {side}",
            f"a pole hanging below the cart, tilted {side}"),
    }[grade]


def cartpole_captions(goal: str, baseline: str) -> TaskCaptions:
    """Groups: pole grade (upright, 5 tilts x 2 sides, hanging) x cart place (left, middle, right)."""
    upright = (goal, goal, goal, "the pole stands straight up on the cart", "an upright pole balanced on a cart",
               "the pole is vertical, pointing up")
    hanging = ("the pole hangs straight down", "the pole points straight down below the cart",
               "a pole hanging down from the cart")
    poles = [("upright", upright)]
    for grade in range(1, 6):
        for side in SIDES:
            poles.append((f"tilt{grade}-{side}", _pole_phrases(grade, side)))
    poles.append(("hanging", hanging))
    names, captions = [], []
    for pole_name, phrases in poles:
        for place_name, place in zip(("left", "middle", "right"), _CART_PLACES):
            plain = tuple(dict.fromkeys(phrases))  # distinct phrases, goal prompt first where it is one
            names.append(f"{pole_name}/{place_name}")
            captions.append(phrases + tuple(f"{p}, the cart {place}" for p in plain[:2]) + (baseline,))

    def grade(env: Any, noise: float, generator: torch.Generator | None) -> torch.Tensor:
        state = env.state_vector()
        x, theta = state[:, 0], state[:, 1]
        theta = torch.remainder(theta + math.pi, 2.0 * math.pi) - math.pi  # the image repeats every turn
        tilt = torch.rad2deg(theta.abs()) + _noise(theta, _POLE_NOISE_DEG * noise, generator)
        pole_grade = torch.bucketize(tilt.clamp(0.0, 180.0), _edges(_POLE_GRADES_DEG, tilt))
        right = (theta > 0).long()  # positive angles tip the pole towards +x, the image's right
        pole = torch.where(pole_grade == 0, 0, torch.where(pole_grade == 6, 11, 1 + (pole_grade - 1) * 2 + right))
        place = torch.bucketize(x + _noise(x, _CART_NOISE * noise, generator), _edges(_CART_EDGES, x))
        return pole * 3 + place

    return TaskCaptions("cartpole", tuple(names), tuple(captions), "pole angle from upright [deg]", grade,
                        goal_groups=(0, 1, 2))


# ---------------------------------------------------------------------------------------------------------------
# MountainCar: the car's position against the flag (goal at x = 0.45)
# ---------------------------------------------------------------------------------------------------------------
# Descending edges: group 0 is at the flag, group 6 high on the left hill, farthest from it.
_CAR_EDGES = (-0.95, -0.65, -0.4, -0.1, 0.2, 0.4)
_CAR_NOISE = 0.03


def mountaincar_captions(goal: str, baseline: str) -> TaskCaptions:
    """Groups: seven grades of the car's position, from next to the flag to high on the left hill."""
    groups = [
        ("at-flag", (goal, goal, goal, "the car has reached the yellow flag at the top of the mountain",
                     "the car is on the mountain peak beside the flag")),
        ("near-flag", ("the car is just below the flag, near the peak",
                       "the car is close to the yellow flag on the right slope")),
        ("right-slope", ("the car is halfway up the right slope, below the flag",
                         "the car climbs the right side of the mountain")),
        ("low-right", ("the car is low on the right slope, far from the flag",
                       "the car is a little right of the valley floor")),
        ("valley", ("the car is at the bottom of the valley, far from the flag",
                    "the car sits in the valley between the hills")),
        ("left-slope", ("the car is on the left slope, far away from the flag",
                        "the car is up the left side of the valley")),
        ("left-hill", ("the car is high on the left hill, as far as possible from the flag",
                       "the car is at the left edge, away from the flag")),
    ]
    names = tuple(n for n, _ in groups)
    captions = tuple(c + (baseline,) for _, c in groups)

    def grade(env: Any, noise: float, generator: torch.Generator | None) -> torch.Tensor:
        x = env.state_vector()[:, 0]
        x = x + _noise(x, _CAR_NOISE * noise, generator)
        return 6 - torch.bucketize(x, _edges(_CAR_EDGES, x))

    return TaskCaptions("mountaincar", names, captions, "car position x [m]", grade)


# ---------------------------------------------------------------------------------------------------------------
# Reach: distance of the red (end effector) and blue (goal) markers, and where the blue one lies in the image
# ---------------------------------------------------------------------------------------------------------------
# Three coarse grades, so that the text side knows the distance only roughly: a reward that were exact on the
# grades (each grade's mean ground truth) scores EPIC 0.23 on the zero-shot evaluation set (five grades: 0.13,
# better than the model should be; see assets/vlm/README.md).
_REACH_EDGES = (0.05, 0.2)
_REACH_NOISE = 0.12  # relative noise on the distance


def reach_captions(goal: str, baseline: str) -> TaskCaptions:
    """Groups: together, then close / far apart x four directions, and out of view."""
    groups = [
        ("together", (goal, goal, goal, "the red object is on top of the blue object",
                      "red and blue overlap in the same spot", "the red and blue objects touch")),
    ]
    for grade, word in ((1, "close"), (2, "far apart")):
        for direction in DIRECTIONS:
            groups.append((f"{word}/{direction}", (
                f"the red and blue objects are {word}",
                f"the blue object is {direction} the red one, they are {word}",
                f"a red object with a blue object {direction} it, {word}",
            )))
    groups.append(("out-of-view", ("only a red object is visible", "the blue object is out of view",
                                   "a single red object on the table")))
    names = tuple(n for n, _ in groups)
    captions = tuple(c + (baseline,) for _, c in groups)

    def grade(env: Any, noise: float, generator: torch.Generator | None) -> torch.Tensor:
        offset = env.goal_position() - env.ee_position()
        # The top camera has the robot's +x up and -y right in the image.
        up, right = offset[:, 0], -offset[:, 1]
        d = torch.sqrt(up * up + right * right)
        half_view = env.cfg.camera_height * math.tan(0.5 * env.cfg.camera_fov)
        visible = torch.maximum(up.abs(), right.abs()) <= half_view
        g = torch.bucketize(d * (1.0 + _noise(d, _REACH_NOISE * noise, generator)), _edges(_REACH_EDGES, d))
        vertical = up.abs() >= right.abs()
        direction = torch.where(vertical, torch.where(up > 0, 0, 1), torch.where(right < 0, 2, 3))
        group = torch.where(g < 1, g, 1 + (g - 1) * 4 + direction)
        return torch.where(visible, group, len(names) - 1)

    return TaskCaptions("reach", names, captions, "marker distance d [m]", grade)


# ---------------------------------------------------------------------------------------------------------------
# ReposeCube: the pink face's angle from up (the ground truth's dtheta), and which face is on top
# ---------------------------------------------------------------------------------------------------------------
# The cube asset's faces: local +x, -x, +y, -y, +z, -z (assets/allegro/cube.xml).
FACE_COLOURS = ("green", "yellow", "orange", "white", "pink", "blue")
_PINK_EDGES_DEG = (15.0, 35.0, 60.0, 120.0)
_PINK_NOISE_DEG = 4.0
_NOT_PINK = ("green", "yellow", "orange", "white", "blue")


def repose_groups(quats: torch.Tensor, noise: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """Caption groups of cube orientations (N, 4) (x, y, z, w; cube to world): 0 pink up (< 15 deg from up), 1
    slightly and 2 clearly tilted (< 35, < 60 deg), then the face on top (5 colours) with pink sideways (3..7,
    < 120 deg) or facing down (8..12). Beyond 60 deg the face on top is never pink (its up component is at most
    0.5, another face's at least 0.61)."""
    q = quats / quats.norm(dim=1, keepdim=True)
    x, y, z, w = q.unbind(dim=1)
    # World-up components of the cube's local axes: the third row of its rotation matrix.
    up_x, up_y, up_z = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
    faces = torch.stack([up_x, -up_x, up_y, -up_y, up_z, -up_z], dim=1)
    angle = torch.rad2deg(torch.acos(up_z.clamp(-1.0, 1.0))) + _noise(up_z, _PINK_NOISE_DEG * noise, generator)
    grade = torch.bucketize(angle.clamp(0.0, 180.0), _edges(_PINK_EDGES_DEG, angle))
    top = faces.argmax(dim=1)
    colour = torch.where(top == 5, 4, top).clamp_max(4)  # index into _NOT_PINK (top is pink only below 60 deg)
    return torch.where(grade < 3, grade, torch.where(grade == 3, 3 + colour, 8 + colour))


def repose_captions(goal: str, baseline: str) -> TaskCaptions:
    """Groups: pink up, slightly / clearly tilted, then the face on top with pink sideways or facing down."""
    groups = [
        ("pink-up", (goal, goal, goal, "the pink side of the cube faces up", "a cube seen from above, pink on top")),
        ("pink-tilted", ("the pink side is on top, slightly tilted", "mostly the pink face, a little of the others")),
        ("pink-oblique", ("the cube is tilted, its pink side seen at an angle",
                          "the pink side and other colours of the cube are visible")),
    ]
    for colour in _NOT_PINK:
        groups.append((f"sideways/{colour}", (f"the {colour} side of the cube faces up",
                                              f"the pink side is turned sideways, the {colour} side is on top")))
    for colour in _NOT_PINK:
        groups.append((f"down/{colour}", (f"the {colour} side of the cube is on top, the pink side faces down",
                                          f"a cube showing its {colour} side, no pink")))
    names = tuple(n for n, _ in groups)
    captions = tuple(c + (baseline,) for _, c in groups)

    def grade(env: Any, noise: float, generator: torch.Generator | None) -> torch.Tensor:
        return repose_groups(env.state_vector()[:, 35:39], noise, generator)  # the state's cube orientation

    return TaskCaptions("repose", names, captions, "pink face angle from up [deg]", grade)


_BUILDERS: dict[str, Callable[[str, str], TaskCaptions]] = {
    "cartpole": cartpole_captions,
    "mountaincar": mountaincar_captions,
    "reach": reach_captions,
    "repose": repose_captions,
}


def captioned_tasks() -> tuple[str, ...]:
    """Tasks with caption templates."""
    return tuple(_BUILDERS)


def caption_task(task: str) -> TaskCaptions:
    """The task's caption groups, with its exact goal and baseline prompts (from its config)."""
    if task not in _BUILDERS:
        raise ValueError(f"no caption templates for task {task!r}; tasks with captions: {sorted(_BUILDERS)}")
    cfg = envs.task_config(task)
    return _BUILDERS[task](cfg.goal_prompt, cfg.baseline_prompt)


class CaptionVocabulary:
    """All caption strings of some tasks in one list, with each task's groups as index tables on ``device``."""

    def __init__(self, tasks: Sequence[str], device: str | torch.device = "cpu"):
        if isinstance(tasks, str) or not tasks:
            raise ValueError(f"tasks must be a non-empty list of task names, got {tasks!r}")
        self.device = torch.device(device)
        self.captions: list[str] = []
        """Every distinct caption, in first-use order (tokenise this once)."""
        index: dict[str, int] = {}
        self._tasks: dict[str, TaskCaptions] = {}
        self._tables: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        for task in tasks:
            described = caption_task(task)
            rows = []
            for group in described.group_captions:
                rows.append([index.setdefault(c, len(index)) for c in group])
            width = max(len(r) for r in rows)
            members = torch.tensor([r + [r[0]] * (width - len(r)) for r in rows], dtype=torch.long)
            counts = torch.tensor([len(r) for r in rows], dtype=torch.long)
            self._tasks[task] = described
            self._tables[task] = (members.to(self.device), counts.to(self.device))
        self.captions.extend(index)  # dicts keep insertion order: index i is caption i

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks, in the order given."""
        return tuple(self._tasks)

    def describer(self, task: str) -> TaskCaptions:
        """The task's :class:`TaskCaptions`."""
        if task not in self._tasks:
            raise ValueError(f"task {task!r} is not in this vocabulary {list(self._tasks)}")
        return self._tasks[task]

    def draw(self, task: str, groups: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """One caption index per image, uniform among its group's templates: (N,) int64 on ``device``."""
        members, counts = self._tables[self.describer(task).task]
        groups = groups.to(self.device)
        if groups.dtype != torch.long or groups.ndim != 1:
            raise ValueError(f"groups must be a (N,) int64 tensor, got {groups.dtype} {tuple(groups.shape)}")
        if groups.numel() and (int(groups.min()) < 0 or int(groups.max()) >= counts.numel()):
            raise ValueError(f"group indices must lie in [0, {counts.numel()}) for {task}")
        u = torch.rand(groups.shape, generator=generator, device=self.device)
        pick = (u * counts[groups]).long().clamp_max(counts[groups] - 1)
        return members[groups, pick]

    def group_captions(self, task: str, group: int) -> tuple[str, ...]:
        """The caption templates of one group (for reports and tests)."""
        return self.describer(task).group_captions[group]
