"""Scripted expert for the PiperX tabletop tasks: IK-based pick-and-place with configurable noise.

Waypoints for the tool centre point (between the finger pads): above the object → down to it → close →
lift → above the container → down to the rim → open → up. Each control step moves the TCP target at most
``max_step`` towards the current waypoint and solves damped-least-squares IK (position + a downward
gripper whose closing axis is across the object) from the current joints, on a private ``MjData``; the
action is absolute joint targets + gripper opening, like a teleoperator's. ``noise`` perturbs the
waypoints (m) and the joint targets (rad) so demos are imperfect but successful.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_rl2.sim.env import PiperXEnv
from lerobot_rl2.sim.scene import JOINT_LIMITS, container_interior

OPEN, CLOSED = 0.06, 0.0


@dataclass
class ExpertConfig:
    waypoint_noise: float = 0.003  # m, per waypoint (x, y, z)
    action_noise: float = 0.005  # rad, per joint target
    max_step: float = 0.035  # m of TCP motion per control step
    close_steps: int = 6
    open_steps: int = 4
    lift_height: float = 0.16


class ScriptedExpert:
    """``act(env) -> action``; call :meth:`reset` with the env after each ``env.reset``."""

    def __init__(self, cfg: ExpertConfig | None = None, seed: int = 0):
        self.cfg = cfg or ExpertConfig()
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reseed(self, episode_seed: int) -> None:
        """Draw the next episode's noise from ``(seed, episode_seed)`` alone, whatever ran before it."""
        self.rng = np.random.default_rng((self.seed, episode_seed))

    def reset(self, env: PiperXEnv) -> None:
        self.env = env
        self.ik_data = mujoco.MjData(env.model)
        self.site = env.model.site("tcp").id
        self.joint_adr = [env._qpos_adr(f"joint{i + 1}") for i in range(6)]
        self.dof_adr = [env.model.jnt_dofadr[env.model.joint(f"joint{i + 1}").id] for i in range(6)]
        self.limits = JOINT_LIMITS[env.variant]
        t = env.spec_task
        obj = env.object_pos()
        c = env.container_center()
        _, rim = container_interior(t.container)
        n = self.cfg.waypoint_noise
        jitter = lambda: self.rng.normal(0, n, 3)  # noqa: E731
        grasp_z = max(obj[2], 0.028)  # finger tips reach 2.5 cm below the TCP: stay clear of the table
        self.closing_axis = self._closing_axis()
        self.plan = [  # (tcp target, gripper, hold steps)
            (np.r_[obj[:2], grasp_z + 0.09] + jitter(), OPEN, 0),
            (np.r_[obj[:2], grasp_z] + jitter() * 0.5, OPEN, 1),
            (np.r_[obj[:2], grasp_z], CLOSED, self.cfg.close_steps),
            (np.r_[obj[:2], self.cfg.lift_height] + jitter(), CLOSED, 0),
            (np.r_[c, self.cfg.lift_height] + jitter(), CLOSED, 0),
            (np.r_[c, rim + 0.03] + jitter() * 0.5, CLOSED, 1),
            (np.r_[c, rim + 0.03], OPEN, self.cfg.open_steps),
            (np.r_[c, self.cfg.lift_height + 0.03], OPEN, 50),
        ]  # fmt: skip
        self.phase = 0
        self.hold = 0
        self.waited = 0
        self.gripper = OPEN
        self.target = self._tcp(env.data.qpos)

    def _closing_axis(self) -> np.ndarray:
        """Horizontal direction the fingers close along: across a lying capsule, along a box face."""
        env = self.env
        xmat = env.data.xmat[env.model.body("target").id].reshape(3, 3)
        if env.spec_task.object.shape == "capsule":
            axis = xmat[:, 2]  # the capsule's long axis; close across it
            d = np.array([-axis[1], axis[0], 0.0])
        else:
            d = np.array([xmat[0, 0], xmat[1, 0], 0.0])
        d /= np.linalg.norm(d) + 1e-9
        # the gripper is symmetric under a half turn: of ±d (and the 90° alternatives for boxes) take the axis
        # closest to the gripper's current closing axis, keeping the wrist roll (j6) away from its limits
        x_now = env.data.site_xmat[env.model.site("tcp").id].reshape(3, 3)[:, 0]
        options = [d, -d]
        if env.spec_task.object.shape != "capsule":
            perp = np.array([-d[1], d[0], 0.0])
            options += [perp, -perp]
        return max(options, key=lambda v: float(v @ x_now))

    def _tcp(self, qpos: np.ndarray) -> np.ndarray:
        self.ik_data.qpos[:] = qpos
        mujoco.mj_kinematics(self.env.model, self.ik_data)
        return self.ik_data.site_xpos[self.site].copy()

    def _ik(self, target: np.ndarray, iters: int = 100) -> np.ndarray:
        m, d = self.env.model, self.ik_data
        d.qpos[:] = self.env.data.qpos
        z_des = np.array([0.0, 0.0, -1.0])
        x_des = self.closing_axis
        r_des = np.column_stack([x_des, np.cross(z_des, x_des), z_des])
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(iters):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            r = d.site_xmat[self.site].reshape(3, 3)
            e_pos = target - d.site_xpos[self.site]
            e_rot = 0.5 * sum(np.cross(r[:, i], r_des[:, i]) for i in (0, 2))
            err = np.r_[e_pos, 0.5 * e_rot]
            if np.linalg.norm(err) < 1e-4:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, self.site)
            j = np.vstack([jacp, 0.5 * jacr])[:, self.dof_adr]
            dq = j.T @ np.linalg.solve(j @ j.T + 1e-3 * np.eye(6), err)
            q = d.qpos[self.joint_adr] + np.clip(dq, -0.2, 0.2)
            d.qpos[self.joint_adr] = np.clip(q, self.limits[:, 0], self.limits[:, 1])
        return d.qpos[self.joint_adr].copy()

    def act(self, env: PiperXEnv) -> np.ndarray:
        goal, gripper, hold = self.plan[min(self.phase, len(self.plan) - 1)]
        delta = goal - self.target
        dist = np.linalg.norm(delta)
        self.target = goal.copy() if dist <= self.cfg.max_step else self.target + delta / dist * self.cfg.max_step
        at_goal = dist <= self.cfg.max_step
        self.waited = self.waited + 1 if at_goal else 0
        # reached when the arm is there, or after a few steps of trying (contacts can stop it short)
        reached = at_goal and (np.linalg.norm(env.data.site_xpos[self.site] - goal) < 0.015 or self.waited > 6)
        if reached:
            self.gripper = gripper
            self.hold += 1
            if self.hold > hold and self.phase < len(self.plan) - 1:
                self.phase += 1
                self.hold = 0
                self.waited = 0
        q = self._ik(self.target) + self.rng.normal(0, self.cfg.action_noise, 6)
        q = np.clip(q, self.limits[:, 0], self.limits[:, 1])
        return np.r_[q, self.gripper].astype(np.float32)


def run_episode(env: PiperXEnv, expert: ScriptedExpert, seed: int, on_step=None) -> bool:
    """Reset with ``seed``, let the expert act until success or the time limit; returns success. The episode
    depends on ``seed`` (and the expert's own) only, so a resumed recording repeats an uninterrupted one.
    ``on_step(obs, action, info)`` sees every step (for recording demos)."""
    obs, info = env.reset(seed=seed)
    expert.reseed(seed)
    expert.reset(env)
    for _ in range(env.max_steps):
        action = expert.act(env)
        next_obs, _, terminated, truncated, info = env.step(action)
        if on_step is not None:
            on_step(obs, action, info)
        obs = next_obs
        if terminated or truncated:
            break
    return bool(info["is_success"])
