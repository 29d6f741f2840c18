"""Writes ``panda.xml``, saft-warp's own MJCF description of a Franka Emika Panda arm.

No robot asset can be downloaded on the project's machines, so the arm is authored here from Franka's
published kinematics: the modified (Craig) DH table and joint limits of Franka's documentation
(shared/reference.md lists them). Masses are approximations that add up to the published ~18 kg; each
link's inertia is that of its capsule/box visuals at uniform density. There are no collision geoms (Reach
needs no contacts) and no gripper joints (two fixed finger boxes only).

Each DH row (a_{i-1}, d_i, alpha_{i-1}) becomes the frame of body ``panda_link{i}`` in its parent:
``RotX(alpha) TransX(a) RotZ(theta) TransZ(d) = Trans(a, -d sin(alpha), d cos(alpha)) RotX(alpha) RotZ(theta)``,
so the body sits at ``(a, -d sin(alpha), d cos(alpha))`` with orientation ``RotX(alpha)`` and a hinge about its
local z axis: Newton's forward kinematics of this file then is the DH chain exactly.

Run ``python assets/franka/make_franka.py`` to rewrite ``assets/franka/panda.xml`` (or pass an output path).
"""

from __future__ import annotations

import argparse
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from saft_warp.assets.inertia import Box, Capsule, box_inertia
from saft_warp.assets.inertia import link_inertial as inertial_of_shapes

#: Franka's published modified-DH rows: (a_{i-1} [m], d_i [m], alpha_{i-1} [rad]) for joints 1..7.
DH_ROWS = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
#: The flange (panda_link8) sits 0.107 m along joint 7's axis.
FLANGE_D = 0.107
#: Joint limits [rad], Franka's datasheet.
JOINT_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
#: Hand frame about the flange: rotated -45 deg about z, as in Franka's own description.
HAND_YAW = -math.pi / 4
#: Tool centre point (between the fingertips) along the hand's z axis [m].
TCP_OFFSET = 0.1034
#: Reflected rotor inertia added to every arm joint [kg m^2]; also keeps explicit PD integration stable.
ARMATURE = 0.1




@dataclass
class Link:
    """One rigid link: its mass and its visual primitives (which also define its inertia)."""

    name: str
    mass: float
    shapes: list = field(default_factory=list)
    rgba: str = "0.95 0.95 0.95 1"


# Visual primitives per link, in that link's own (DH) frame. Link i's frame sits at joint i; the next
# joint's position in it is the next DH row's (a, -d sin(alpha), d cos(alpha)).
LINKS = (
    Link("panda_link0", 2.9, [Capsule((-0.04, 0.0, 0.05), (0.0, 0.0, 0.2), 0.075)]),
    Link("panda_link1", 2.7, [Capsule((0.0, 0.0, -0.19), (0.0, 0.0, 0.0), 0.065)]),
    Link("panda_link2", 2.7, [Capsule((0.0, 0.0, 0.0), (0.0, -0.19, 0.0), 0.065)]),
    Link("panda_link3", 2.4, [Capsule((0.0, 0.0, -0.13), (0.0, 0.0, 0.0), 0.06),
                              Capsule((0.0, 0.0, 0.0), (0.0825, 0.0, 0.0), 0.055)]),
    Link("panda_link4", 2.4, [Capsule((0.0, 0.0, 0.0), (-0.0825, 0.0, 0.0), 0.055),
                              Capsule((-0.0825, 0.0, 0.0), (-0.0825, 0.12, 0.0), 0.055)]),
    Link("panda_link5", 2.6, [Capsule((0.0, 0.0, -0.25), (0.0, 0.0, 0.0), 0.055)]),
    Link("panda_link6", 1.5, [Capsule((0.0, 0.0, 0.0), (0.088, 0.0, 0.0), 0.05)]),
    Link("panda_link7", 0.5, [Capsule((0.0, 0.0, -0.03), (0.0, 0.0, 0.08), 0.045)], "0.3 0.3 0.3 1"),
    Link("panda_hand", 0.73, [Box((0.0, 0.0, 0.03), (0.03, 0.1, 0.03)),
                              Box((0.0, 0.03, 0.08), (0.01, 0.01, 0.025)),
                              Box((0.0, -0.03, 0.08), (0.01, 0.01, 0.025))], "0.3 0.3 0.3 1"),
)


def _fmt(values) -> str:
    # Round away float noise such as d * cos(pi / 2) = 2e-17 so the file reads as the table does.
    return " ".join(f"{round(float(v), 12) + 0.0:.10g}" for v in values)


def _quat_rotx(alpha: float) -> tuple[float, float, float, float]:
    """MJCF quaternion (w, x, y, z) of a rotation by ``alpha`` about x."""
    return (math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)


def _inertia_about_centre(shape, mass: float) -> np.ndarray:
    """Inertia tensor of one primitive about its own centre, in the link frame."""
    if isinstance(shape, Box):
        return box_inertia(shape, mass)
    # Capsule as a solid cylinder of the same mass whose length includes the caps: close enough for an
    # approximate link, and exact in its symmetry (axial vs transverse).
    axis = np.subtract(shape.p1, shape.p0).astype(float)
    length = float(np.linalg.norm(axis)) + 2.0 * shape.r
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    axial = 0.5 * mass * shape.r**2
    transverse = mass * (3.0 * shape.r**2 + length**2) / 12.0
    return transverse * np.eye(3) + (axial - transverse) * np.outer(axis, axis)


def link_inertial(link: Link) -> tuple[np.ndarray, np.ndarray]:
    """(centre of mass, inertia tensor about it) of a link, its mass spread over its primitives by volume."""
    return inertial_of_shapes(link.mass, link.shapes, _inertia_about_centre)


def _add_link_contents(body: ET.Element, link: Link) -> None:
    com, inertia = link_inertial(link)
    ET.SubElement(
        body,
        "inertial",
        pos=_fmt(com),
        mass=_fmt([link.mass]),
        fullinertia=_fmt([inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]),
    )
    for k, shape in enumerate(link.shapes):
        name = f"{link.name}_visual{k}"
        if isinstance(shape, Capsule):
            ET.SubElement(body, "geom", name=name, type="capsule", fromto=_fmt(shape.p0 + shape.p1),
                          size=_fmt([shape.r]), rgba=link.rgba, **{"class": "visual"})
        else:
            ET.SubElement(body, "geom", name=name, type="box", pos=_fmt(shape.pos), size=_fmt(shape.half),
                          rgba=link.rgba, **{"class": "visual"})


def build_mjcf() -> ET.ElementTree:
    """The Panda as an MJCF tree: base fixed to the world at the origin, seven hinges, a fixed hand."""
    root = ET.Element("mujoco", model="panda")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    default = ET.SubElement(root, "default")
    visual = ET.SubElement(default, "default", **{"class": "visual"})
    ET.SubElement(visual, "geom", contype="0", conaffinity="0", group="2")
    worldbody = ET.SubElement(root, "worldbody")

    parent = ET.SubElement(worldbody, "body", name=LINKS[0].name, pos="0 0 0")
    _add_link_contents(parent, LINKS[0])
    for i, ((a, d, alpha), (lower, upper)) in enumerate(zip(DH_ROWS, JOINT_LIMITS), start=1):
        link = LINKS[i]
        pos = (a, -d * math.sin(alpha), d * math.cos(alpha))
        body = ET.SubElement(parent, "body", name=link.name, pos=_fmt(pos), quat=_fmt(_quat_rotx(alpha)))
        ET.SubElement(body, "joint", name=f"panda_joint{i}", type="hinge", axis="0 0 1",
                      range=_fmt([lower, upper]), armature=_fmt([ARMATURE]))
        _add_link_contents(body, link)
        parent = body
    # The hand is fixed to link 7 at the flange (no joint element: MJCF's weld to the parent).
    hand = ET.SubElement(parent, "body", name=LINKS[8].name, pos=_fmt((0.0, 0.0, FLANGE_D)),
                         quat=_fmt((math.cos(HAND_YAW / 2), 0.0, 0.0, math.sin(HAND_YAW / 2))))
    _add_link_contents(hand, LINKS[8])
    ET.indent(root, space="  ")
    return ET.ElementTree(root)


def mjcf_text() -> str:
    """The file's exact text (also used by the tests to check the checked-in file is current)."""
    total_mass = sum(link.mass for link in LINKS)
    header = (
        "<!-- Franka Emika Panda arm for saft-warp, written by assets/franka/make_franka.py: do not edit by hand.\n"
        "     Kinematics: Franka's published modified-DH table and joint limits. Masses and inertias are\n"
        f"     approximations (total {total_mass:.2f} kg). End effector (TCP): {TCP_OFFSET} m along\n"
        "     panda_hand's z axis. -->\n"
    )
    return header + ET.tostring(build_mjcf().getroot(), encoding="unicode") + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default=str(Path(__file__).with_name("panda.xml")), help="output path")
    args = parser.parse_args()
    Path(args.out).write_text(mjcf_text())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
