"""``PiperXEnv``: the PiperX-like arm on a tabletop, as a gymnasium env following LeRobot's conventions.

- action: 7 absolute targets — 6 joint angles (rad) and the gripper opening (m, 0 … 0.07), like LeRobot's
  real arms; clipped to the variant's limits;
- observation: ``pixels`` = {``front``, ``wrist``} uint8 (H, W, 3) and ``agent_pos`` = 6 joints + opening;
- ``info["is_success"]`` on **every** step (LeRobot 0.6.1's eval counts a missing key as a success), computed
  from geometry: the object's centre inside the container's interior footprint, below its rim, and at rest
  (linear speed < 5 cm/s; a round object may keep rolling slightly in place);
- ``task_description`` = the instruction.

Headless rendering uses ``MUJOCO_GL=egl`` (set by default here) or ``osmesa``.
"""

from __future__ import annotations

import os
from typing import ClassVar

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import mujoco
import numpy as np

from lerobot_rl2.sim import CAMERAS
from lerobot_rl2.sim.scene import (
    GRIPPER_STROKE,
    HOME,
    JOINT_LIMITS,
    SceneObject,
    container_interior,
    container_parts,
    scene_xml,
)
from lerobot_rl2.sim.tasks import TaskSpec, get_task


class PiperXEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str | TaskSpec = "cube_in_toolbox", image_size: int = 64, variant: str = "piper",
                 fps: int = 10, task_file: str | None = None, render_mode: str = "rgb_array",
                 episode_length: int | None = None, terminate_on_success: bool = True, video_size: int = 256,
                 ):  # fmt: skip
        super().__init__()
        self.spec_task = task if isinstance(task, TaskSpec) else get_task(task, task_file)
        self.variant = variant
        self.image_size = image_size
        self.video_size = video_size
        self._front: np.ndarray | None = None  # the last observation's front frame
        self.fps = fps
        self.render_mode = render_mode
        self.max_steps = episode_length or self.spec_task.max_steps
        self.terminate_on_success = terminate_on_success
        self.task_description = self.spec_task.instruction
        self.task = self.spec_task.name
        low = np.r_[JOINT_LIMITS[variant][:, 0], 0.0].astype(np.float32)
        high = np.r_[JOINT_LIMITS[variant][:, 1], GRIPPER_STROKE].astype(np.float32)
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        img = gym.spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({c: img for c in CAMERAS}),
            "agent_pos": gym.spaces.Box(low - 0.5, high + 0.5, dtype=np.float32),
        })  # fmt: skip
        self._build(light=float(np.mean(self.spec_task.light)))
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._steps = 0

    # ------------------------------------------------------------------------------------ model
    def _build(self, light: float) -> None:
        t = self.spec_task
        objs = [SceneObject("target", t.object.shape, t.object.size, t.object.rgba, (0.3, 0.1, 0.05),
                            mass=t.object.mass)]  # fmt: skip
        objs += container_parts(t.container, (0.0, 0.0), t.container_rgba)
        for name, d in t.distractors.items():
            objs.append(SceneObject(f"distractor_{name}", d.shape, d.size, d.rgba, (0.38, 0.04, 0.05), mass=d.mass))
        # containers are static geoms of one body so they can be moved per episode
        self._container_names = [o.name for o in objs if not o.free]
        xml = scene_xml(objs, self.variant, light=light, offwidth=max(640, self.image_size))
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._base_body_pos = {n: self.model.body(n).pos.copy() for n in self._container_names}
        self._light = light

    @property
    def n_substeps(self) -> int:
        return max(1, round(1.0 / (self.fps * self.model.opt.timestep)))

    def _qpos_adr(self, joint: str) -> int:
        return self.model.jnt_qposadr[self.model.joint(joint).id]

    def _set_free(self, body: str, xyz: np.ndarray, yaw: float) -> None:
        adr = self._qpos_adr(f"{body}_joint")
        self.data.qpos[adr : adr + 3] = xyz
        self.data.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]

    def object_pos(self) -> np.ndarray:
        return self.data.xpos[self.model.body("target").id].copy()

    def container_center(self) -> np.ndarray:
        return self._container.copy()

    # -------------------------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        t = self.spec_task
        mujoco.mj_resetData(self.model, self.data)
        c = np.array([rng.uniform(*t.container_xy[0]), rng.uniform(*t.container_xy[1])])
        for n in self._container_names:
            self.model.body(n).pos[:2] = self._base_body_pos[n][:2] + c
        self._container = c
        o = np.array([rng.uniform(*t.object_xy[0]), rng.uniform(*t.object_xy[1])])
        self._set_free("target", np.r_[o, t.object.size[-1] + 0.002 if t.object.shape != "capsule" else
                                       t.object.size[0] + 0.002], rng.uniform(-np.pi, np.pi))  # fmt: skip
        if t.object.shape == "capsule":  # lying on the table
            adr = self._qpos_adr("target_joint")
            yaw = rng.uniform(-np.pi, np.pi)
            q_yaw = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
            q_lie = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
            self.data.qpos[adr + 3 : adr + 7] = _quat_mul(q_yaw, q_lie)
        for name, d in t.distractors.items():
            xy = np.array([rng.uniform(*t.distractor_xy[0]), rng.uniform(*t.distractor_xy[1])])
            self._set_free(f"distractor_{name}", np.r_[xy, d.size[-1] + 0.002], rng.uniform(-np.pi, np.pi))
        self.model.vis.headlight.diffuse[:] = rng.uniform(*t.light)
        self.data.qpos[[self._qpos_adr(f"joint{i + 1}") for i in range(6)]] = HOME
        self.data.qpos[self._qpos_adr("finger_left")] = self.data.qpos[self._qpos_adr("finger_right")] = 0.03
        self.data.ctrl[:6] = HOME
        self.data.ctrl[6] = 0.03
        mujoco.mj_forward(self.model, self.data)
        for _ in range(50):  # let objects settle
            mujoco.mj_step(self.model, self.data)
        self._steps = 0
        return self._obs(), self._info()

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"PiperXEnv action must be 7 finite values (6 joints rad + gripper m), got {a}")
        a = np.clip(a, self.action_space.low, self.action_space.high)
        self.data.ctrl[:6] = a[:6]
        self.data.ctrl[6] = a[6] / 2
        for _ in range(self.n_substeps):
            mujoco.mj_step(self.model, self.data)
        self._steps += 1
        info = self._info()
        terminated = bool(info["is_success"]) and self.terminate_on_success
        truncated = self._steps >= self.max_steps
        return self._obs(), float(info["is_success"]), terminated, truncated, info

    # ---------------------------------------------------------------------------- observation
    def joint_state(self) -> np.ndarray:
        q = [self.data.qpos[self._qpos_adr(f"joint{i + 1}")] for i in range(6)]
        opening = self.data.qpos[self._qpos_adr("finger_left")] + self.data.qpos[self._qpos_adr("finger_right")]
        return np.r_[q, opening].astype(np.float32)

    def render_camera(self, camera: str, size: int | None = None) -> np.ndarray:
        size = size or self.image_size
        renderer = self._renderers.get(size)
        if renderer is None:  # one renderer per size: observations and eval videos alternate sizes every step
            renderer = self._renderers[size] = mujoco.Renderer(self.model, size, size)
        renderer.update_scene(self.data, camera=camera)
        return renderer.render().copy()

    def _obs(self) -> dict:
        pixels = {c: self.render_camera(c) for c in CAMERAS}
        self._front = pixels["front"]
        return {"pixels": pixels, "agent_pos": self.joint_state()}

    def render(self):
        """The front camera at ``video_size`` (lerobot-eval's videos); at the observations' size it is the last
        observation's frame, of this very state (render is called after reset / step): no second render."""
        if self.video_size == self.image_size and self._front is not None:
            return self._front.copy()
        return self.render_camera("front", self.video_size)

    def is_success(self) -> bool:
        half, rim = container_interior(self.spec_task.container)
        p = self.object_pos()
        inside = np.all(np.abs(p[:2] - self._container) <= half)
        dof = self.model.jnt_dofadr[self.model.joint("target_joint").id]
        speed = np.linalg.norm(self.data.qvel[dof : dof + 3])  # linear velocity of the free joint
        return bool(inside and p[2] < rim and speed < 0.05)

    def _info(self) -> dict:
        return {"is_success": self.is_success()}

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers = {}


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])  # fmt: skip
