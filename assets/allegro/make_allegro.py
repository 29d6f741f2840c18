"""Writes ``allegro_hand.xml`` and ``cube.xml``: saft-warp's own MJCF descriptions of an Allegro-like
four-finger hand and of the six-coloured cube it reorients (ReposeCube, paper appendix A.4).

No robot asset can be downloaded on the project's machines, so the hand is authored here from the Allegro
Hand's public specifications: four fingers of four joints each (16 DoF), the thumb opposed; finger segments of
54 mm (proximal), 38.4 mm (middle) and 44 mm (distal, to the fingertip's surface) after a 16.4 mm
abduction knuckle; the thumb's 35 / 17.7 / 51.4 / 54 mm; Wonik's published joint ranges; 1.08 kg in all. Every
link is a capsule of 12 mm radius (visual and collision alike), the palm a 95 x 113 x 40 mm box. Inertias are
those of the primitives at uniform density within each link's mass.

Frames. The palm body's origin is the centre of the palm surface; +z is the palm normal (the hand is built
palm up), +x points from the wrist to the fingertips, and the thumb sits on the -y side (a right hand).
Finger flexion turns about -y, so positive angles curl the fingers up over the palm; abduction turns about the
palm normal. The thumb's first joint (rotation, 0.263..1.396 rad) swings it from beside the palm up into
opposition, its second (0.105..1.163 rad) swings it towards the fingers, the last two curl it over the palm.

The cube is a free body: a 60 mm collision box (about Isaac Lab's 57 mm DexCube, density 400 kg/m^3 as there)
and six thin visual plates, one per face, each its own colour; the pink one is on the cube's local +z face.

The drives are not in the file: the task configures them (PD gains, as Isaac Lab configures its Allegro in
the articulation config rather than in the asset). Run ``python assets/allegro/make_allegro.py`` to rewrite
both files (or pass an output folder).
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

#: Capsule radius of every finger and thumb link [m] (Allegro links are 19.6 x 27.5 mm in section).
LINK_RADIUS = 0.012
#: Palm box (along the fingers, across, thickness) [m]; its top face is the palm surface at z = 0.
PALM_SIZE = (0.095, 0.113, 0.040)
#: Finger segment lengths between joints [m]: abduction knuckle, proximal, middle; the distal segment's
#: capsule ends LINK_RADIUS short of DISTAL_REACH so that the fingertip's surface lies DISTAL_REACH out.
KNUCKLE_LENGTH = 0.0164
PROXIMAL_LENGTH = 0.054
MIDDLE_LENGTH = 0.0384
DISTAL_REACH = 0.044
#: Thumb segments [m]: base (rotation joint to the swing joint), swing link, proximal, distal (to the tip surface).
THUMB_LENGTHS = (0.035, 0.0177, 0.0514, 0.054)
#: Finger bases: (name, y of the base on the palm's front edge [m], splay about the palm normal [rad]).
FINGERS = (("index", -0.0435, -0.0873), ("middle", 0.0, 0.0), ("ring", 0.0435, 0.0873))
#: Thumb base below the palm's thumb-side edge, near the wrist [m].
THUMB_BASE = (-0.060, -0.052, -0.022)
#: Joint ranges [rad] (Wonik's Allegro Hand v4 limits), in chain order.
FINGER_LIMITS = ((-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618))
THUMB_LIMITS = ((0.263, 1.396), (0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719))
#: Link masses [kg]: fingers (knuckle, proximal, middle, distal with tip), thumb likewise; the palm takes the
#: rest of the published 1.08 kg.
FINGER_MASSES = (0.0119, 0.065, 0.0355, 0.0264)
THUMB_MASSES = (0.0176, 0.0119, 0.038, 0.0556)
TOTAL_MASS = 1.08
PALM_MASS = TOTAL_MASS - 3 * sum(FINGER_MASSES) - sum(THUMB_MASSES)
#: Joint properties written into the file (the task may override them): reflected rotor inertia [kg m^2] (it
#: also keeps MuJoCo's explicit position gain stable at the task's 1/120 s step), dry friction [N m]
#: (Isaac Lab's 0.01) and the largest drive torque [N m] (Isaac Lab's effort limit 0.5).
ARMATURE = 0.002
FRICTIONLOSS = 0.01
EFFORT_LIMIT = 0.5
#: Contact friction (sliding, torsional, rolling) of the hand and the cube.
FRICTION = (1.0, 0.005, 0.0001)

#: Cube edge [m], mass [kg] (density 400 kg/m^3) and face plate thickness [m].
CUBE_SIZE = 0.06
CUBE_MASS = 400.0 * CUBE_SIZE**3
PLATE_THICKNESS = 0.001
#: Face colours (linear RGB): outward normal in the cube's frame -> (name, colour). Pink is the goal face.
CUBE_FACES = (
    ((0, 0, 1), "pink", (1.0, 0.4, 0.7)),
    ((0, 0, -1), "blue", (0.1, 0.25, 0.85)),
    ((1, 0, 0), "green", (0.15, 0.65, 0.2)),
    ((-1, 0, 0), "yellow", (0.95, 0.85, 0.1)),
    ((0, 1, 0), "orange", (1.0, 0.5, 0.05)),
    ((0, -1, 0), "white", (0.97, 0.97, 0.97)),
)
PINK_FACE_NORMAL = (0.0, 0.0, 1.0)

HAND_RGBA = "0.18 0.18 0.2 1"
TIP_RGBA = "0.85 0.85 0.85 1"




@dataclass
class Link:
    """One body of the chain: where it sits in its parent, the joint that moves it, its mass and geometry."""

    name: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]  # MJCF order (w, x, y, z)
    joint: str | None
    axis: tuple[float, float, float]
    limits: tuple[float, float]
    mass: float
    shapes: list = field(default_factory=list)
    rgba: str = HAND_RGBA
    children: list = field(default_factory=list)


def _fmt(values) -> str:
    # Round away float noise (cos(pi / 2) = 6e-17) so the file reads as the numbers above.
    return " ".join(f"{round(float(v), 12) + 0.0:.10g}" for v in values)


def _quat_z(angle: float) -> tuple[float, float, float, float]:
    """MJCF quaternion (w, x, y, z) of a rotation by ``angle`` about z."""
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


def _inertia_about_centre(shape, mass: float) -> np.ndarray:
    """Inertia tensor of one solid primitive of ``mass`` about its centre, in the link frame."""
    if isinstance(shape, Box):
        return box_inertia(shape, mass)
    # A solid capsule: cylinder (length L) plus two hemispherical caps, mass shared by volume.
    r = shape.r
    axis = np.subtract(shape.p1, shape.p0).astype(float)
    length = float(np.linalg.norm(axis))
    axis = axis / length if length > 0 else np.array([0.0, 0.0, 1.0])
    v_cyl, v_caps = math.pi * r * r * length, 4.0 / 3.0 * math.pi * r**3
    m_cyl, m_caps = mass * v_cyl / (v_cyl + v_caps), mass * v_caps / (v_cyl + v_caps)
    axial = m_cyl * r * r / 2 + m_caps * 2 * r * r / 5
    # Caps: a sphere's own inertia about its centre plus the parallel shift of each hemisphere's centroid
    # (3 r / 8 past the cylinder's end).
    transverse = (m_cyl * (3 * r * r + length * length) / 12
                  + m_caps * (2 * r * r / 5 + length * length / 4 + 3 * length * r / 8))
    return transverse * np.eye(3) + (axial - transverse) * np.outer(axis, axis)


def link_inertial(link: Link) -> tuple[np.ndarray, np.ndarray]:
    """(centre of mass, inertia tensor about it) of a link, its mass spread over its primitives by volume."""
    return inertial_of_shapes(link.mass, link.shapes, _inertia_about_centre)


def finger_chain(name: str, y: float, splay: float) -> Link:
    """One finger: abduction knuckle, then proximal, middle and distal links flexing about -y."""
    r = LINK_RADIUS
    distal = Link(f"{name}_distal", (MIDDLE_LENGTH, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), f"{name}_joint_3",
                  (0.0, -1.0, 0.0), FINGER_LIMITS[3], FINGER_MASSES[3],
                  [Capsule((0.0, 0.0, 0.0), (DISTAL_REACH - r, 0.0, 0.0), r)], TIP_RGBA)
    middle = Link(f"{name}_middle", (PROXIMAL_LENGTH, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), f"{name}_joint_2",
                  (0.0, -1.0, 0.0), FINGER_LIMITS[2], FINGER_MASSES[2],
                  [Capsule((0.0, 0.0, 0.0), (MIDDLE_LENGTH, 0.0, 0.0), r)], children=[distal])
    proximal = Link(f"{name}_proximal", (KNUCKLE_LENGTH, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), f"{name}_joint_1",
                    (0.0, -1.0, 0.0), FINGER_LIMITS[1], FINGER_MASSES[1],
                    [Capsule((0.0, 0.0, 0.0), (PROXIMAL_LENGTH, 0.0, 0.0), r)], children=[middle])
    # The knuckle's axis lies one link radius under the palm surface, so a straight finger is flush with it.
    return Link(f"{name}_knuckle", (0.0, y, -r), _quat_z(splay), f"{name}_joint_0", (0.0, 0.0, 1.0),
                FINGER_LIMITS[0], FINGER_MASSES[0],
                [Capsule((0.0, 0.0, 0.0), (KNUCKLE_LENGTH, 0.0, 0.0), r)], children=[proximal])


def thumb_chain() -> Link:
    """The thumb: links run along their local -y. Joint 0 turns about -x (lifting the thumb from beside the palm
    up into opposition), joint 1 about local z (towards the fingers), joints 2 and 3 about local -x (curling the
    thumb towards local +z, which faces the palm's centre once the thumb is raised)."""
    r = LINK_RADIUS
    base, swing, proximal, distal = THUMB_LENGTHS
    tip = Link("thumb_distal", (0.0, -proximal, 0.0), (1.0, 0.0, 0.0, 0.0), "thumb_joint_3", (-1.0, 0.0, 0.0),
               THUMB_LIMITS[3], THUMB_MASSES[3], [Capsule((0.0, 0.0, 0.0), (0.0, -(distal - r), 0.0), r)], TIP_RGBA)
    prox = Link("thumb_proximal", (0.0, -swing, 0.0), (1.0, 0.0, 0.0, 0.0), "thumb_joint_2", (-1.0, 0.0, 0.0),
                THUMB_LIMITS[2], THUMB_MASSES[2], [Capsule((0.0, 0.0, 0.0), (0.0, -proximal, 0.0), r)], children=[tip])
    swing_link = Link("thumb_swing", (0.0, -base, 0.0), (1.0, 0.0, 0.0, 0.0), "thumb_joint_1", (0.0, 0.0, 1.0),
                      THUMB_LIMITS[1], THUMB_MASSES[1], [Capsule((0.0, 0.0, 0.0), (0.0, -swing, 0.0), r)],
                      children=[prox])
    return Link("thumb_base", THUMB_BASE, (1.0, 0.0, 0.0, 0.0), "thumb_joint_0", (-1.0, 0.0, 0.0), THUMB_LIMITS[0],
                THUMB_MASSES[0], [Capsule((0.0, 0.0, 0.0), (0.0, -base, 0.0), r)], children=[swing_link])


def palm() -> Link:
    length, width, thickness = PALM_SIZE
    shapes = [Box((-length / 2, 0.0, -thickness / 2), (length / 2, width / 2, thickness / 2))]
    return Link("palm", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), None, (0.0, 0.0, 0.0), (0.0, 0.0), PALM_MASS,
                shapes, children=[*(finger_chain(*f) for f in FINGERS), thumb_chain()])


#: Joint names in the order of the task's 16 actions: index, middle, ring (abduction, proximal, middle, distal),
#: then the thumb (rotation, swing, proximal, distal).
JOINT_NAMES = tuple(f"{f}_joint_{k}" for f, _, _ in FINGERS for k in range(4)) + tuple(
    f"thumb_joint_{k}" for k in range(4))
JOINT_LIMITS = FINGER_LIMITS * 3 + THUMB_LIMITS


def _add_geoms(body: ET.Element, link: Link) -> None:
    for k, shape in enumerate(link.shapes):
        if isinstance(shape, Capsule):
            ET.SubElement(body, "geom", name=f"{link.name}_geom{k}", type="capsule", fromto=_fmt(shape.p0 + shape.p1),
                          size=_fmt([shape.r]), rgba=link.rgba)
        else:
            ET.SubElement(body, "geom", name=f"{link.name}_geom{k}", type="box", pos=_fmt(shape.pos),
                          size=_fmt(shape.half), rgba=link.rgba)


def _add_link(parent: ET.Element, link: Link) -> None:
    body = ET.SubElement(parent, "body", name=link.name, pos=_fmt(link.pos), quat=_fmt(link.quat))
    com, inertia = link_inertial(link)
    ET.SubElement(body, "inertial", pos=_fmt(com), mass=_fmt([link.mass]),
                  fullinertia=_fmt([inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2],
                                    inertia[1, 2]]))
    if link.joint is not None:
        ET.SubElement(body, "joint", name=link.joint, type="hinge", axis=_fmt(link.axis), range=_fmt(link.limits))
    _add_geoms(body, link)
    for child in link.children:
        _add_link(body, child)


def _header_defaults(root: ET.Element) -> None:
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    default = ET.SubElement(root, "default")
    ET.SubElement(default, "joint", armature=_fmt([ARMATURE]), frictionloss=_fmt([FRICTIONLOSS]),
                  actuatorfrcrange=_fmt([-EFFORT_LIMIT, EFFORT_LIMIT]))
    ET.SubElement(default, "geom", friction=_fmt(FRICTION), condim="3")
    visual = ET.SubElement(default, "default", **{"class": "visual"})
    ET.SubElement(visual, "geom", contype="0", conaffinity="0", group="2")


def build_hand() -> ET.ElementTree:
    """The hand as an MJCF tree: the palm fixed to the world (no joint), 16 hinges below it."""
    root = ET.Element("mujoco", model="allegro_hand")
    _header_defaults(root)
    worldbody = ET.SubElement(root, "worldbody")
    _add_link(worldbody, palm())
    ET.indent(root, space="  ")
    return ET.ElementTree(root)


def build_cube() -> ET.ElementTree:
    """The cube as an MJCF tree: a free body, an (uncoloured) collision box and six coloured face plates."""
    root = ET.Element("mujoco", model="cube")
    _header_defaults(root)
    worldbody = ET.SubElement(root, "worldbody")
    body = ET.SubElement(worldbody, "body", name="cube", pos="0 0 0")
    ET.SubElement(body, "freejoint", name="cube_joint")
    h, t = CUBE_SIZE / 2, PLATE_THICKNESS
    inertia = CUBE_MASS * CUBE_SIZE**2 / 6.0
    ET.SubElement(body, "inertial", pos="0 0 0", mass=_fmt([CUBE_MASS]), diaginertia=_fmt([inertia] * 3))
    ET.SubElement(body, "geom", name="cube_collision", type="box", size=_fmt([h, h, h]), rgba="0.5 0.5 0.5 1")
    for normal, name, color in CUBE_FACES:
        n = np.asarray(normal, dtype=float)
        # Plate k's outer side is face k. The top and bottom plates span their whole faces, the x plates stop
        # short of them, the y plates short of all four others: no two plates share a visible surface (no
        # flicker), and seen straight along a face normal only that face's colour shows.
        axis = int(np.flatnonzero(n)[0])
        half = np.full(3, h - t)
        half[axis] = t / 2
        if axis == 2:
            half[:] = (h, h, t / 2)
        elif axis == 0:
            half[1] = h
        ET.SubElement(body, "geom", name=f"cube_face_{name}", type="box", pos=_fmt(n * (h - t / 2)),
                      size=_fmt(half), rgba=_fmt([*color, 1.0]), **{"class": "visual"})
    ET.indent(root, space="  ")
    return ET.ElementTree(root)


def hand_text() -> str:
    """The exact text of ``allegro_hand.xml`` (the tests check that the checked-in file is current)."""
    header = (
        "<!-- Allegro-like hand for saft-warp, written by assets/allegro/make_allegro.py: do not edit by hand.\n"
        "     Palm frame: origin at the palm surface's centre, +z the palm normal (palm up), +x to the\n"
        f"     fingertips, thumb on -y. 16 hinges; total mass {TOTAL_MASS:.2f} kg; drives are set by the task. -->\n"
    )
    return header + ET.tostring(build_hand().getroot(), encoding="unicode") + "\n"


def cube_text() -> str:
    """The exact text of ``cube.xml``."""
    header = (
        "<!-- Six-coloured cube for saft-warp's ReposeCube, written by assets/allegro/make_allegro.py: do not edit\n"
        f"     by hand. Edge {CUBE_SIZE * 1000:.0f} mm, mass {CUBE_MASS * 1000:.1f} g; the pink face is the cube's "
        "local +z face. -->\n"
    )
    return header + ET.tostring(build_cube().getroot(), encoding="unicode") + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default=str(Path(__file__).parent), help="output folder")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "allegro_hand.xml").write_text(hand_text())
    (out / "cube.xml").write_text(cube_text())
    print(f"wrote {out / 'allegro_hand.xml'} and {out / 'cube.xml'}")


if __name__ == "__main__":
    main()
