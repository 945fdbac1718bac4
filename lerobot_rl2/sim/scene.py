"""MJCF of a PiperX-like arm on a tabletop, written with primitive geoms only (nothing to download).

The arm's kinematic chain is the public PiPER chain (the ``mujoco_menagerie/agilex_piper`` body frames, "old"
zero, i.e. piper_sdk ``dh_is_offset=0``): forward kinematics agree with ``piper_sdk``'s
``C_PiperForwardKinematics(0)`` to 1.5 mm (tested). Joint limits are the conservative AgileX SDK values per
variant. PiPER X differs from PiPER by its wrist (an offset j4 pitch / j5 yaw / j6 roll, not public as a
MuJoCo model); here ``variant="piper_x"`` changes the limits only and keeps the PiPER wrist geometry.

Frame: the table top is z = 0, the arm base at the origin, +x forward. Cameras: ``front`` (placed like the
paper's D405, in front of the arm looking back at the workspace) and ``wrist`` (on link 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# rad; AgileX SDK / pyAgxArm limits (the conservative ones), per variant
JOINT_LIMITS = {
    "piper": np.array(
        [[-2.6179, 2.6179], [0.0, 3.14], [-2.967, 0.0], [-1.745, 1.745], [-1.22, 1.22], [-2.0944, 2.0944]]
    ),
    "piper_x": np.array(
        [[-2.6179938, 2.6179938], [0.0, 3.1415926], [-2.9670597, 0.0], [-1.553343, 1.553343], [-1.553343, 1.553343],
         [-2.0943951, 2.0943951]]
    ),
}  # fmt: skip
GRIPPER_STROKE = 0.07  # m, total opening of the standard PiPER gripper
HOME = np.array([0.0, 1.2, -1.0, 0.0, 0.9, 0.0])  # joint rad; a pose looking down at the table

# (body, pos, quat, capsule end point in the body frame) of the public chain
_CHAIN = [
    ("link1", "0 0 0.123", "0.707105 0 0 -0.707108", "0 0 0"),
    ("link2", "0 0 0", "0.499998 0.5 -0.500002 -0.5", "0.28358 0.028726 0"),
    ("link3", "0.28358 0.028726 0", "0.998726 0 0 0.0504536", "-0.24221 0.068514 0"),
    ("link4", "-0.24221 0.068514 0", "0.544767 -0.544769 -0.450809 0.450808", "0 0 0"),
    ("link5", "0 0 0", "0.707105 0.707108 0 0", "0 0.091 0.0014165"),
    ("link6", "0 0.091 0.0014165", "0 0 -0.707105 -0.707108", "0 0 0.06"),
]


@dataclass
class SceneObject:
    """A primitive body in the scene (task object, container part or distractor)."""

    name: str
    shape: str  # box | cylinder | capsule | sphere
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    free: bool = True
    mass: float = 0.05


def _arm_xml(variant: str) -> str:
    lim = JOINT_LIMITS[variant]
    open_tags, close_tags = [], []
    for i, (name, pos, quat, end) in enumerate(_CHAIN):
        radius = 0.035 if i < 3 else 0.028
        look = f'size="{radius}" rgba="0.85 0.85 0.88 1" class="arm"'
        if end != "0 0 0":
            geom = f'<geom type="capsule" fromto="0 0 0 {end}" {look} mass="0.4"/>'
        else:
            geom = f'<geom type="sphere" {look} mass="0.3"/>'

        open_tags.append(
            f'<body name="{name}" pos="{pos}" quat="{quat}" gravcomp="1">'
            f'<joint name="joint{i + 1}" axis="0 0 1" range="{lim[i, 0]} {lim[i, 1]}"/>{geom}'
        )
        close_tags.append("</body>")
    gripper = f"""
      <geom type="box" size="0.045 0.012 0.02" pos="0 0 0.075" rgba="0.2 0.2 0.22 1" mass="0.2" class="arm"/>
      <camera name="wrist" pos="0.05 0 0.06" xyaxes="0 1 0 1 0 0" fovy="80"/>
      <site name="tcp" pos="0 0 0.135" size="0.005" rgba="1 0 0 0"/>
      <body name="finger_left" pos="0 0 0.1" gravcomp="1">
        <joint name="finger_left" type="slide" axis="1 0 0" range="0 {GRIPPER_STROKE / 2}" damping="5"/>
        <geom name="pad_left" class="arm" type="box" size="0.006 0.011 0.03" pos="0.006 0 0.03"
              rgba="0.15 0.15 0.15 1" friction="2 0.05 0.001" mass="0.03"/>
      </body>
      <body name="finger_right" pos="0 0 0.1" gravcomp="1">
        <joint name="finger_right" type="slide" axis="-1 0 0" range="0 {GRIPPER_STROKE / 2}" damping="5"/>
        <geom name="pad_right" class="arm" type="box" size="0.006 0.011 0.03" pos="-0.006 0 0.03"
              rgba="0.15 0.15 0.15 1" friction="2 0.05 0.001" mass="0.03"/>
      </body>"""
    base = (
        '<body name="base_link">'
        '<geom type="cylinder" size="0.055 0.06" pos="0 0 0.06" rgba="0.3 0.3 0.32 1" class="arm"/>'
    )
    return base + "".join(open_tags) + gripper + "".join(close_tags) + "</body>"


def look_at(pos: tuple[float, float, float], target: tuple[float, float, float]) -> str:
    """MuJoCo ``xyaxes`` of a camera at ``pos`` looking at ``target`` with the world z axis up."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.4f}" for v in (*x, *y))


# The front camera, placed like the paper's D405: in front of and beside the arm, looking at the workspace.
FRONT_CAMERA_POS = (0.85, -0.52, 0.55)
WORKSPACE_CENTER = (0.28, -0.02, 0.03)


def _object_xml(o: SceneObject) -> str:
    size = " ".join(f"{s:g}" for s in o.size)
    rgba = " ".join(f"{c:g}" for c in o.rgba)
    pos = " ".join(f"{p:g}" for p in o.pos)
    joint = f'<freejoint name="{o.name}_joint"/>' if o.free else ""
    return (f'<body name="{o.name}" pos="{pos}">{joint}<geom name="{o.name}_geom" type="{o.shape}" size="{size}" '
            f'rgba="{rgba}" mass="{o.mass}" friction="1.5 0.05 0.001" condim="4"/></body>')  # fmt: skip


def container_parts(kind: str, center: tuple[float, float], rgba: tuple[float, ...]) -> list[SceneObject]:
    """Static geoms of a container: ``toolbox`` / ``basket`` (open boxes), ``plate``, ``towel``."""
    x, y = center
    if kind == "plate":
        return [SceneObject(f"{kind}", "cylinder", (0.07, 0.005), rgba, (x, y, 0.005), free=False)]
    if kind == "towel":
        return [SceneObject(f"{kind}", "box", (0.07, 0.05, 0.003), rgba, (x, y, 0.003), free=False)]
    hx, hy, hz = (0.075, 0.055, 0.03) if kind == "toolbox" else (0.065, 0.065, 0.04)
    t = 0.005
    return [
        SceneObject(f"{kind}_floor", "box", (hx, hy, t), rgba, (x, y, t), free=False),
        SceneObject(f"{kind}_wall_n", "box", (hx, t, hz), rgba, (x, y + hy, hz), free=False),
        SceneObject(f"{kind}_wall_s", "box", (hx, t, hz), rgba, (x, y - hy, hz), free=False),
        SceneObject(f"{kind}_wall_e", "box", (t, hy, hz), rgba, (x + hx, y, hz), free=False),
        SceneObject(f"{kind}_wall_w", "box", (t, hy, hz), rgba, (x - hx, y, hz), free=False),
    ]


def container_interior(kind: str) -> tuple[np.ndarray, float]:
    """(half extents (x, y) of the region that counts as "in/on", height of its rim) relative to its center."""
    return {
        "toolbox": (np.array([0.07, 0.05]), 0.065),
        "basket": (np.array([0.06, 0.06]), 0.085),
        "plate": (np.array([0.065, 0.065]), 0.06),
        "towel": (np.array([0.07, 0.05]), 0.06),
    }[kind]


def scene_xml(objects: list[SceneObject], variant: str = "piper", light: float = 0.7, offwidth: int = 640) -> str:
    """The full MJCF: arm, table, lights, cameras and the given objects."""
    body = "\n".join(_object_xml(o) for o in objects)
    return f"""
<mujoco model="piperx_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual><global offwidth="{offwidth}" offheight="{offwidth}"/><quality shadowsize="0"/>
    <headlight ambient="{0.35 * light:g} {0.35 * light:g} {0.35 * light:g}" diffuse="{light:g} {light:g} {light:g}"/>
  </visual>
  <default>
    <joint damping="3" armature="0.05"/>
    <geom solref="0.005 1" solimp="0.95 0.99 0.001" contype="1" conaffinity="3"/>
    <!-- arm geoms touch the world and the objects but not each other (no self-collision) -->
    <default class="arm"><geom contype="2" conaffinity="1"/></default>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="1 1 0.05" rgba="0.55 0.45 0.35 1"/>
    <light pos="0.3 0 1.2" dir="0 0 -1" diffuse="{light:g} {light:g} {light:g}"/>
    <camera name="front" pos="{" ".join(map(str, FRONT_CAMERA_POS))}" xyaxes="{look_at(FRONT_CAMERA_POS, WORKSPACE_CENTER)}"
            fovy="52"/>
    {_arm_xml(variant)}
    {body}
  </worldbody>
  <equality><joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0"/></equality>
  <actuator>
    {"".join(f'<position name="act{i + 1}" joint="joint{i + 1}" kp="300" kv="30" ctrlrange="{JOINT_LIMITS[variant][i, 0]} {JOINT_LIMITS[variant][i, 1]}" forcerange="-60 60"/>' for i in range(6))}
    <position name="gripper" joint="finger_left" kp="400" kv="20" ctrlrange="0 {GRIPPER_STROKE / 2}" forcerange="-15 15"/>
  </actuator>
</mujoco>"""  # noqa: E501
