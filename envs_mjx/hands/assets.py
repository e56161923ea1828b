"""Shadow-hand assets for the dual-hand tasks.

The hand is the OpenAI Shadow hand MJCF, the model Bi-DexHands loads
(`mjcf/open_ai_assets/hand/shadow_hand.xml` there), read from the files the PyPI package
`gymnasium-robotics` ships (`gymnasium_robotics/envs/assets/hand/{shared,robot}.xml`). Nothing
is downloaded. The MJCF is reduced to what MJX simulates well:

* visual meshes are dropped by default (MJX never renders them; `visual_meshes=True` keeps
  them for CPU rendering), and the convex-mesh forearm collider becomes a box of the mesh's
  bounding box (mesh collisions are the slow path in MJX);
* the two 1 mm "visual" boxes of the thumb (which inherit a colliding class in the original
  file) are removed;
* joint frictionloss (0.001 N m) and the 0.01 rad joint-limit margin are removed;
* every contact uses condim 3 (the original distal capsules use condim 4: torsional friction
  doubles their constraint rows for little benefit here); the 19 explicit finger/thumb
  self-collision pairs keep condim 1;
* of the 44 fixed tendons only the four `*J1c` couplings (distal joint follows the middle
  joint, as on the real hand) are kept - the other 40 only restate joint limits - and the
  sensors are dropped (observations read `mjx.Data` directly).

A hand keeps the original kinematics: 24 hinge joints, 20 position servos (wrist 2, fingers
and thumb 18; the four distal joints are driven through the coupling tendons), with the
original gains and force limits. Both agents get this *right* hand, as in Bi-DexHands, whose
"left" hand (`shadow_hand1.xml`) is the same right-hand model under the prefix `robot1:`.

Scenes are assembled with `mujoco.MjSpec`: one attached copy of the hand per agent (prefix
`h0_` / `h1_`) on a frame at the Bi-DexHands actor pose, optionally with a free joint (the
"floating base" of the 26-dim tasks), plus the task's procedural objects.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import pathlib
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

# ---------------------------------------------------------------------------------------------
# Names (without the agent prefix). Order = qpos order inside one hand.
JOINTS: tuple[str, ...] = (
    "WRJ1", "WRJ0",
    "FFJ3", "FFJ2", "FFJ1", "FFJ0",
    "MFJ3", "MFJ2", "MFJ1", "MFJ0",
    "RFJ3", "RFJ2", "RFJ1", "RFJ0",
    "LFJ4", "LFJ3", "LFJ2", "LFJ1", "LFJ0",
    "THJ4", "THJ3", "THJ2", "THJ1", "THJ0",
)  # fmt: skip
# The 20 position servos, in the original actuator order (= Bi-DexHands action order).
ACTUATORS: tuple[str, ...] = (
    "A_WRJ1", "A_WRJ0",
    "A_FFJ3", "A_FFJ2", "A_FFJ1",
    "A_MFJ3", "A_MFJ2", "A_MFJ1",
    "A_RFJ3", "A_RFJ2", "A_RFJ1",
    "A_LFJ4", "A_LFJ3", "A_LFJ2", "A_LFJ1",
    "A_THJ4", "A_THJ3", "A_THJ2", "A_THJ1", "A_THJ0",
)  # fmt: skip
FINGERTIP_BODIES: tuple[str, ...] = ("ffdistal", "mfdistal", "rfdistal", "lfdistal", "thdistal")
# Bi-DexHands measures "finger position" 2 cm out along the distal body's z axis and the "hand
# position" at palm + (0, -0.02, 0.08) in the palm frame (in front of the palm, where objects
# are held). Both are sites here.
FINGERTIP_SITE_OFFSET = (0.0, 0.0, 0.02)
PALM_CENTER_OFFSET = (0.0, -0.02, 0.08)

NUM_JOINTS = len(JOINTS)  # 24
NUM_ACTUATORS = len(ACTUATORS)  # 20
PREFIXES = ("h0_", "h1_")

# The hand-mount frame of the original file ("robot0:hand mount", euler 1.5708 0 3.14159): at
# an identity actor pose the fingers point along -y and the palm faces +z.
MOUNT_EULER_XYZ = (1.5708, 0.0, 3.14159)

# Forearm collision box: the bounding box of `forearm_electric_cvx.stl` in the forearm frame
# (measured once from the compiled original model; centre, half sizes, quat).
_FOREARM_BOX_POS = (0.0, 0.00957, 0.15381)
_FOREARM_BOX_QUAT = (0.24015, 0.00157, 0.00688, -0.97071)
_FOREARM_BOX_SIZE = (0.06802, 0.06854, 0.11467)

# Contact bits. Hands touch objects and (where present) the table, never each other (the
# original hand geoms are contype 1 / conaffinity 0, so two hands never collide in the
# OpenAI model either); objects touch hands, the table/floor and other objects.
HAND_CONTYPE, HAND_CONAFFINITY = 1, 0
OBJECT_CONTYPE, OBJECT_CONAFFINITY = 2, 1 | 2 | 4
FLOOR_CONTYPE, FLOOR_CONAFFINITY = 4, 2  # floor: objects only
TABLE_CONTYPE, TABLE_CONAFFINITY = 4 | 1, 2  # table: objects and hands (4 matches objects)


def gym_hand_dir() -> pathlib.Path:
    """The hand asset folder inside the installed gymnasium-robotics package.

    Located with ``find_spec`` rather than imported: importing ``gymnasium_robotics`` registers
    every gymnasium environment it has (slow, and it prints deprecation notices).
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("the hand tasks need the PyPI package gymnasium-robotics (its MJCF)")
    return pathlib.Path(spec.submodule_search_locations[0]) / "envs" / "assets" / "hand"


# ---------------------------------------------------------------------------------------------
# Rotations (numpy, build time).
def quat_mul(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def axis_angle_quat(axis: Sequence[float], angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def euler_zyx_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """IsaacGym's `gymapi.Quat.from_euler_zyx(roll, pitch, yaw)`: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    qx = axis_angle_quat((1, 0, 0), roll)
    qy = axis_angle_quat((0, 1, 0), pitch)
    qz = axis_angle_quat((0, 0, 1), yaw)
    return quat_mul(qz, quat_mul(qy, qx))


def euler_xyz_intrinsic_quat(x: float, y: float, z: float) -> np.ndarray:
    """MJCF `euler` with the default eulerseq "xyz" (intrinsic): R = Rx Ry Rz."""
    return quat_mul(
        axis_angle_quat((1, 0, 0), x),
        quat_mul(axis_angle_quat((0, 1, 0), y), axis_angle_quat((0, 0, 1), z)),
    )


def mount_quat(actor_quat: Sequence[float]) -> np.ndarray:
    """World orientation of the hand mount for a Bi-DexHands actor orientation."""
    return quat_mul(actor_quat, euler_xyz_intrinsic_quat(*MOUNT_EULER_XYZ))


# ---------------------------------------------------------------------------------------------
# The hand MJCF.
def _strip_prefix(tree: ET.Element) -> None:
    """Drop the 'robot0:' name prefix everywhere (the agent prefix is added on attach)."""
    for el in tree.iter():
        for k, v in list(el.attrib.items()):
            if "robot0:" in v:
                el.attrib[k] = v.replace("robot0:", "")


@functools.lru_cache(maxsize=4)
def hand_xml(visual_meshes: bool = False) -> str:
    """The MJX-ready single-hand MJCF as a string (see the module docstring for the edits).

    With `visual_meshes=True` the STL visual meshes stay and are referenced by absolute path
    into the installed package.
    """
    root_dir = gym_hand_dir()
    shared = ET.fromstring((root_dir / "shared.xml").read_text())
    robot = ET.fromstring((root_dir / "robot.xml").read_text())
    asset_xml = ET.fromstring("<x>" + (root_dir / "shared_asset.xml").read_text() + "</x>")
    for tree in (shared, robot, asset_xml):
        _strip_prefix(tree)

    model = ET.Element("mujoco", model="shadow_hand")
    ET.SubElement(model, "compiler", angle="radian", autolimits="true")
    model.append(_edited_defaults(_child(shared, "default")))
    model.append(_deduplicated_contacts(_child(shared, "contact")))
    model.append(_coupling_tendons(_child(shared, "tendon")))
    actuator = _child(shared, "actuator")
    for act in actuator:
        act.attrib.pop("user", None)
    model.append(actuator)
    if visual_meshes:
        model.append(_visual_mesh_assets(asset_xml, root_dir.parent / "stls" / "hand"))
    world = ET.SubElement(model, "worldbody")
    world.append(_edited_hand_bodies(_child(robot, "body"), visual_meshes))
    return ET.tostring(model, encoding="unicode")


def _child(tree: ET.Element, tag: str) -> ET.Element:
    """``tree``'s first ``tag`` child; the gymnasium-robotics files always have one."""
    element = tree.find(tag)
    if element is None:
        raise ValueError(f"the Shadow-hand MJCF has no <{tag}> (gymnasium-robotics changed?)")
    return element


def _edited_defaults(default: ET.Element) -> ET.Element:
    """The default classes without materials, with MJX-friendly contact and joint settings."""
    for el in default.iter():
        el.attrib.pop("material", None)
    for cls in default.iter("default"):
        name = cls.get("class")
        geom = cls.find("geom")
        if name == "asset_class" and geom is not None:
            geom.set("condim", "3")
            # The original 0.5 mm margin creates contacts before touch; MJX pays for them.
            geom.set("margin", "0")
        joint = cls.find("joint")
        if name == "asset_class" and joint is not None:
            # Frictionloss 0.001 N m is negligible next to the servos but costs MJX a
            # constraint row per dof (48 static rows) and makes the Newton problem
            # non-smooth; the 0.01 rad limit margin kept every straight finger's limit row
            # active at rest.
            joint.set("frictionloss", "0")
            joint.set("margin", "0")
        if name == "DC_Hand" and geom is not None:
            geom.set("contype", str(HAND_CONTYPE))
            geom.set("conaffinity", str(HAND_CONAFFINITY))
            geom.set("group", "0")
            geom.set("rgba", "0.35 0.45 0.6 1")
    return default


def _deduplicated_contacts(contact: ET.Element) -> ET.Element:
    """The explicit contact pairs, each once (the original lists C_lfdistal-C_rfdistal twice)."""
    seen = set()
    for pair in list(contact):
        key = frozenset((pair.get("geom1"), pair.get("geom2")))
        if key in seen:
            contact.remove(pair)
        seen.add(key)
    return contact


def _coupling_tendons(tendon: ET.Element) -> ET.Element:
    """Only the four ``*J1c`` distal couplings; the other fixed tendons restate joint limits."""
    for fixed in list(tendon):
        if not fixed.get("name", "").endswith("J1c"):
            tendon.remove(fixed)
        else:
            fixed.attrib.pop("user", None)
    return tendon


def _visual_mesh_assets(asset_xml: ET.Element, stl_dir: pathlib.Path) -> ET.Element:
    """An ``<asset>`` of the STL visual meshes by absolute path (the forearm collider is a box)."""
    asset = ET.Element("asset")
    for mesh in asset_xml.iter("mesh"):
        if mesh.get("name") == "forearm_cvx":
            continue
        mesh.set("file", str(stl_dir / mesh.get("file")))
        asset.append(mesh)
    return asset


def _edited_hand_bodies(mount: ET.Element, visual_meshes: bool) -> ET.Element:
    """The hand's body tree at the origin: the forearm a box, the thumb's visual boxes and
    touch sites gone, the mesh geoms kept only with ``visual_meshes``, fingertip and palm
    sites added."""
    mount.set("pos", "0 0 0")
    mount.set("euler", "0 0 0")  # the scene frame carries the mount orientation
    for body in mount.iter("body"):
        for geom in list(body.findall("geom")):
            name = geom.get("name", "")
            if name == "C_forearm":
                geom.attrib.pop("mesh")
                geom.attrib.pop("euler")
                geom.set("type", "box")
                geom.set("pos", " ".join(map(str, _FOREARM_BOX_POS)))
                geom.set("quat", " ".join(map(str, _FOREARM_BOX_QUAT)))
                geom.set("size", " ".join(map(str, _FOREARM_BOX_SIZE)))
            elif name in ("V_thbase", "V_thhub") or (geom.get("mesh") and not visual_meshes):
                body.remove(geom)
            elif geom.get("mesh"):
                geom.set("rgba", "0.93 0.93 0.93 1")
        for site in list(body.findall("site")):
            if site.get("name", "").startswith("Tch_"):
                body.remove(site)
        for joint in body.findall("joint"):
            joint.attrib.pop("user", None)
        name = body.get("name", "")
        if name in FINGERTIP_BODIES:
            ET.SubElement(body, "site", name=name[:2] + "tip", pos=_fmt(FINGERTIP_SITE_OFFSET))
        if name == "palm":
            ET.SubElement(body, "site", name="palm_center", pos=_fmt(PALM_CENTER_OFFSET))
    return mount


def _fmt(v: Sequence[float]) -> str:
    return " ".join(f"{x:g}" for x in v)


def hand_spec(floating: bool, visual_meshes: bool = False) -> mujoco.MjSpec:
    """One hand as an `MjSpec`; `floating` adds a free joint to the hand mount."""
    spec = mujoco.MjSpec.from_string(hand_xml(visual_meshes))
    mount = spec.body("hand mount")
    # Bi-DexHands' hands have gravity disabled; gravcomp does the same here.
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
    if floating:
        mount.add_freejoint(name="base")
    return spec


# ---------------------------------------------------------------------------------------------
# Scenes.
@dataclasses.dataclass(frozen=True)
class HandPlacement:
    """Where a hand goes: the Bi-DexHands actor pose (position, (w,x,y,z) quaternion)."""

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    floating: bool


@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """MuJoCo options of a hand scene (see docs/DECISIONS.md, "Dual-hand environments")."""

    timestep: float = 1.0 / 120.0
    iterations: int = 4
    ls_iterations: int = 6
    # Per-condim-group caps on contacts that reach the solver (deepest kept) and per type-pair
    # caps on candidate pairs that reach the narrow phase (nearest kept).
    max_contact_points: int = 24
    max_geom_pairs: int = 12
    impratio: float = 1.0
    self_collision: bool = True


def build_scene(
    placements: Sequence[HandPlacement],
    add_objects: Callable[[mujoco.MjSpec], None],
    options: PhysicsOptions = PhysicsOptions(),
    *,
    visual_meshes: bool = False,
    floor_height: float | None = 0.0,
) -> mujoco.MjSpec:
    """Assemble the scene spec: hands at `placements`, then the task's objects.

    Args:
      placements: one per agent, in agent order.
      add_objects: adds the task's bodies to the (still uncompiled) spec.
      options: solver / contact settings.
      floor_height: z of a floor plane colliding with objects only (None: no floor).
    """
    spec = mujoco.MjSpec()
    spec.modelname = "dual_shadow_hands"
    spec.compiler.degree = False
    opt = spec.option
    opt.timestep = options.timestep
    opt.iterations = options.iterations
    opt.ls_iterations = options.ls_iterations
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.impratio = options.impratio
    opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.add_numeric(name="max_contact_points", data=[options.max_contact_points])
    spec.add_numeric(name="max_geom_pairs", data=[options.max_geom_pairs])
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480

    world = spec.worldbody
    world.add_light(pos=(0, 0, 2.5), dir=(0, 0, -1), type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    if floor_height is not None:
        world.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=(2, 2, 0.1),
            pos=(0, 0, floor_height),
            rgba=(0.25, 0.3, 0.35, 1),
            contype=FLOOR_CONTYPE,
            conaffinity=FLOOR_CONAFFINITY,
        )

    for prefix, place in zip(PREFIXES, placements, strict=True):
        frame = world.add_frame(pos=place.pos, quat=mount_quat(place.quat))
        hand = hand_spec(place.floating, visual_meshes)
        if not options.self_collision:
            for pair in list(hand.pairs):
                hand.delete(pair)
        spec.attach(hand, frame=frame, prefix=prefix)

    add_objects(spec)
    return spec


def compile_scene(spec: mujoco.MjSpec) -> mujoco.MjModel:
    """Compile and post-process (per-dof settings MJCF cannot express)."""
    return spec.compile()
