"""A simulated PiPER on python-can's ``virtual`` bus: the driver, ``lerobot-record`` and ``lerobot-rollout`` run
against it with no hardware (``--robot.can_interface=virtual --robot.sim_arm=true``).

:class:`SimulatedPiperArm` answers the frames ``piper-sdk`` sends (enable / disable, motion mode, joint and gripper
targets, emergency stop, firmware query) and streams the feedback a real arm streams (status, joints, gripper,
driver states with their enable bits), from the bundled simulator's MuJoCo model (:mod:`lerobot_rl2.sim`). Like the
real arm it holds its position when enabled without a target, ignores targets while disabled, moves toward a
target no faster than its speed percentage allows, and reports joints in the *firmware's* zero (``new``: 2° off the
model's on j2/j3). Tests can cut its feedback (:meth:`set_silent`) or raise a fault (:meth:`set_fault`).

:class:`PiperXSimCamera` (``type: piperx_sim`` in ``--robot.cameras``) renders its scene.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, ClassVar

import numpy as np
from lerobot.cameras.camera import Camera

from lerobot_rl2.robot import protocol as proto

logger = logging.getLogger(__name__)

MAX_JOINT_SPEED = 3.0  # rad/s at 100 % speed
MAX_GRIPPER_SPEED = 0.1  # m/s
# Frames handled per tick: like the real arm, feedback keeps streaming however fast commands arrive (a flood is
# worked off over the next ticks instead of starving the feedback, which the driver would read as CAN loss).
MAX_FRAMES_PER_TICK = 256


def zero_offset(firmware_zero: str) -> np.ndarray:
    """Model angle − firmware angle, per joint (rad): the new firmware zero is 2° off the model's on j2 / j3."""
    off = np.zeros(6)
    if firmware_zero == "new":
        off[1], off[2] = np.radians(2.0), np.radians(-2.0)
    return off


class VirtualBusNode:
    """A device on python-can's virtual bus: its own bus on ``channel`` and a daemon thread running ``_run``."""

    def __init__(self, channel: str):
        self.channel = channel
        self._stop = threading.Event()
        self._bus: Any = None
        self._thread: threading.Thread | None = None

    def _start_node(self, name: str) -> None:
        import can

        self._bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self._thread = threading.Thread(target=self._run, name=f"{name}-{self.channel}", daemon=True)
        self._thread.start()

    def _send(self, frames: list[tuple[int, bytes]]) -> bool:
        """Send 8-byte frames; False once the bus is gone (the node then stops)."""
        import can

        try:
            for arb, data in frames:
                self._bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        except can.CanError:
            return False
        return True

    def _stop_node(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def _run(self) -> None:
        raise NotImplementedError


class SimulatedPiperArm(VirtualBusNode):
    """A PiPER answering on ``channel`` of python-can's virtual bus, physics stepped in real time."""

    registry: ClassVar[dict[str, SimulatedPiperArm]] = {}  # by channel: cameras find their arm here

    def __init__(self, channel: str, variant: str = "piper", task: str = "cube_in_toolbox", rate_hz: float = 100.0,
                 firmware_zero: str = "new", seed: int = 0):  # fmt: skip
        from lerobot_rl2.sim.env import PiperXEnv

        super().__init__(channel)
        self.env = PiperXEnv(task=task, variant=variant, image_size=64)
        self.env.reset(seed=seed)
        self.model, self.data = self.env.model, self.env.data
        self.rate_hz = rate_hz
        self.offset = zero_offset(firmware_zero)
        self.lock = threading.Lock()
        self.enabled = np.zeros(6, dtype=bool)
        self.gripper_enabled = False
        self.speed = 0.0  # fraction of MAX_JOINT_SPEED (MotionCtrl_2)
        self.ctrl_mode, self.move_mode, self.mit = 0, 0, 0
        self.status, self.err_code = proto.ARM_NORMAL, 0
        self.target = self.joints()[:6].astype(np.float64)
        self.gripper_target = float(self.joints()[6])
        self.ctrl = np.r_[self.target, self.gripper_target]  # what the actuators track (rate-limited target)
        self.silent = False
        self.users = 0  # acquire_sim_arm / release_sim_arm
        self.joint_commands: list[np.ndarray] = []  # every complete JointCtrl, model frame, rad
        self.command_times: list[float] = []  # time.perf_counter() at each joint_commands entry
        self.gripper_commands: list[float] = []  # every GripperCtrl opening, m
        self.enable_commands: list[tuple[int, int]] = []
        self._pending: dict[int, tuple[int, int]] = {}

    # --------------------------------------------------------------------------------- lifecycle
    def start(self) -> SimulatedPiperArm:
        if self.channel in self.registry and self.registry[self.channel] is not self:
            raise RuntimeError(f"a simulated arm already runs on {self.channel!r}")
        self.registry[self.channel] = self
        self._start_node("sim-piper")
        return self

    def stop(self) -> None:
        self._stop_node()
        self.registry.pop(self.channel, None)
        self.env.close()

    def set_silent(self, silent: bool = True) -> None:
        """Stop (or resume) all feedback, as an unplugged CAN cable would."""
        self.silent = silent

    def set_fault(self, status: int = 0x07, err_code: int = 0) -> None:
        """Report an arm fault (default: collision) in the status frame."""
        self.status, self.err_code = status, err_code

    # ------------------------------------------------------------------------------------ state
    def joints(self) -> np.ndarray:
        """(7,) model-frame joints (rad) and gripper opening (m)."""
        return self.env.joint_state().astype(np.float64)

    # -------------------------------------------------------------------------------- the loop
    def _run(self) -> None:
        dt = 1.0 / self.rate_hz
        n_sub = max(1, round(dt / self.model.opt.timestep))
        tick, next_t = 0, time.monotonic()
        while not self._stop.is_set():
            for _ in range(MAX_FRAMES_PER_TICK):
                if (msg := self._bus.recv(timeout=0)) is None:
                    break
                self._handle(msg.arbitration_id, bytes(msg.data))
            with self.lock:
                self._physics(dt, n_sub)
                frames = [] if self.silent else self._feedback(tick)
            if not self._send(frames):  # the virtual bus is going down with the test
                return
            tick += 1
            next_t += dt
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _physics(self, dt: float, n_sub: int) -> None:
        import mujoco

        moving = self.enabled.all() and self.status == proto.ARM_NORMAL
        if moving:  # the firmware's speed limit: the tracked target approaches the commanded one
            step = MAX_JOINT_SPEED * max(self.speed, 0.01) * dt
            self.ctrl[:6] += np.clip(self.target - self.ctrl[:6], -step, step)
        if self.gripper_enabled:
            g = MAX_GRIPPER_SPEED * dt
            self.ctrl[6] += np.clip(self.gripper_target - self.ctrl[6], -g, g)
        self.data.ctrl[:6] = self.ctrl[:6]
        self.data.ctrl[6] = self.ctrl[6] / 2
        for _ in range(n_sub):
            mujoco.mj_step(self.model, self.data)

    def _feedback(self, tick: int) -> list[tuple[int, bytes]]:
        q = self.joints()
        mdeg = [proto.rad_to_mdeg(v) for v in q[:6] - self.offset]
        moving = bool(np.abs(self.target - q[:6]).max() > 1e-3)
        frames = [
            (proto.ARM_STATUS, proto.arm_status(self.ctrl_mode, self.status, self.move_mode, moving, self.err_code))
        ]
        frames += proto.joint_frames(mdeg)
        frames.append((proto.GRIPPER_FEEDBACK, proto.gripper_feedback(round(q[6] * 1e6), 0, self.gripper_enabled)))
        if tick % 5 == 0:  # driver states at a fifth of the rate, as the real arm's low-speed frames
            frames += [(proto.DRIVER_INFO[i], proto.driver_info(bool(self.enabled[i]))) for i in range(6)]
        return frames

    def _handle(self, arb: int, data: bytes) -> None:
        with self.lock:
            if arb == proto.ENABLE:
                motor, flag = data[0], data[1]
                self.enable_commands.append((motor, flag))
                idx = list(range(6)) if motor in (7, 0xFF) else [motor - 1] if 1 <= motor <= 6 else []
                was = self.enabled.copy()
                for i in idx:
                    self.enabled[i] = flag == 0x02
                newly = self.enabled & ~was
                q = self.joints()
                self.target[newly] = q[:6][newly]  # enabling holds the current position: no motion
                self.ctrl[:6][newly] = q[:6][newly]
                if motor == 0xFF:
                    self.gripper_enabled = flag == 0x02
            elif arb == proto.MOTION_CTRL_2:
                self.ctrl_mode, self.move_mode, self.speed, self.mit = data[0], data[1], data[2] / 100.0, data[3]
            elif arb == proto.MOTION_CTRL_1:
                if data[0] == 0x01:
                    self.status = proto.ARM_EMERGENCY_STOP
                elif data[0] == 0x02:
                    self.status, self.err_code = proto.ARM_NORMAL, 0
            elif arb in proto.JOINT_CTRL:
                self._pending[arb] = proto.unpack_pair(data)
                if arb == proto.JOINT_CTRL[-1] and len(self._pending) == 3:  # the SDK sends the three in order
                    mdeg = [v for a in proto.JOINT_CTRL for v in self._pending[a]]
                    self._pending = {}
                    target = np.array([proto.mdeg_to_rad(v) for v in mdeg]) + self.offset
                    self.joint_commands.append(target)
                    self.command_times.append(time.perf_counter())
                    if self.enabled.all() and self.ctrl_mode == 0x01:  # CAN control mode only
                        self.target = target
            elif arb == proto.GRIPPER_CTRL:
                angle, _effort, code, _zero = proto.unpack_gripper_ctrl(data)
                self.gripper_enabled = bool(code & 0x01)
                self.gripper_commands.append(angle / 1e6)
                if self.gripper_enabled:
                    self.gripper_target = angle / 1e6
            elif arb == proto.FIRMWARE and data[0] == 0x01:
                self._firmware_reply()

    def _firmware_reply(self) -> None:
        self._send([(proto.FIRMWARE, b"\x00\x00S-V1.6"), (proto.FIRMWARE, b"-3\x00\x00\x00\x00\x00\x00")])


def acquire_sim_arm(channel: str, variant: str, task: str, firmware_zero: str) -> SimulatedPiperArm:
    """The simulated arm on ``channel``, started if none runs yet (the robot and a simulated leader share it, in
    whichever order LeRobot connects them); :func:`release_sim_arm` stops it after the last user."""
    arm = SimulatedPiperArm.registry.get(channel)
    if arm is None:
        arm = SimulatedPiperArm(channel, variant, task, firmware_zero=firmware_zero).start()
    elif (arm.env.variant, arm.env.task, tuple(arm.offset)) != (variant, task, tuple(zero_offset(firmware_zero))):
        raise ValueError(
            f"the simulated arm on {channel!r} runs {arm.env.variant}/{arm.env.task}, not {variant}/{task}"
        )
    arm.users += 1
    return arm


def release_sim_arm(arm: SimulatedPiperArm) -> None:
    arm.users -= 1
    if arm.users <= 0:
        arm.stop()


class PiperXSimCamera(Camera):
    """LeRobot camera (``type: piperx_sim``) rendering the simulated arm's scene on ``config.can_channel``."""

    def __init__(self, config: Any):
        super().__init__(config)
        self.config = config
        self._renderer = None
        self._arm: SimulatedPiperArm | None = None

    def __str__(self) -> str:
        return f"PiperXSimCamera({self.config.camera}@{self.config.can_channel})"

    @property
    def is_connected(self) -> bool:
        return self._arm is not None

    @staticmethod
    def find_cameras() -> list[dict[str, Any]]:
        return [
            {"type": "piperx_sim", "id": f"{ch}/{c}"} for ch in SimulatedPiperArm.registry for c in ("front", "wrist")
        ]

    def connect(self, warmup: bool = True) -> None:
        arm = SimulatedPiperArm.registry.get(self.config.can_channel)
        if arm is None:
            raise ConnectionError(
                f"no simulated arm on CAN channel {self.config.can_channel!r}: piperx_sim cameras need "
                "--robot.can_interface=virtual --robot.sim_arm=true on the same --robot.can_channel (connect the robot "
                "before its cameras)."
            )
        self._arm = arm

    def read(self, color_mode: Any = None) -> np.ndarray:
        import mujoco

        if self._arm is None:
            raise ConnectionError(f"{self} is not connected")
        if self._renderer is None:  # created in the thread that reads (GL contexts are per thread)
            self._renderer = mujoco.Renderer(self._arm.model, self.height, self.width)
        with self._arm.lock:
            self._renderer.update_scene(self._arm.data, camera=self.config.camera)
        return self._renderer.render().copy()

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._arm = None
