"""``--teleop.type=piperx_leader``: a PiPER leader (master) arm as a LeRobot teleoperator.

A PiPER leader in teach mode streams its joint and gripper *targets* as control frames (0x155–0x157, 0x159) on
its CAN bus; ``piper-sdk`` decodes them (``GetArmJointCtrl`` / ``GetArmGripperCtrl``). :class:`PiperXLeader`
reads them in the follower's units (rad in the model's zero, gripper opening in m), so
``lerobot-record --robot.type=piperx --teleop.type=piperx_leader`` records demonstrations.

:class:`SimulatedPiperLeader` (``--teleop.sim_expert=true``, virtual bus) is a leader arm driven by the bundled
scripted expert, planning on the simulated follower's scene: demonstrations recorded through the whole CAN path.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from lerobot.teleoperators.teleoperator import Teleoperator

from lerobot_rl2.robot import protocol as proto
from lerobot_rl2.robot.config_piperx import PiperXLeaderConfig
from lerobot_rl2.robot.piperx import MOTORS, open_sdk
from lerobot_rl2.robot.sim_arm import SimulatedPiperArm, VirtualBusNode, acquire_sim_arm, release_sim_arm, zero_offset

logger = logging.getLogger(__name__)


class SimulatedPiperLeader(VirtualBusNode):
    """Streams the scripted expert's targets for the follower on ``follower_channel`` as leader control frames."""

    def __init__(self, channel: str, follower: SimulatedPiperArm, firmware_zero: str = "new", expert_hz: float = 10.0,
                 rate_hz: float = 50.0, seed: int = 0):  # fmt: skip
        from lerobot_rl2.sim.expert import ScriptedExpert

        super().__init__(channel)
        self.follower = follower
        self.offset = zero_offset(firmware_zero)
        self.expert = ScriptedExpert(seed=seed)
        with follower.lock:
            self.expert.reset(follower.env)
            self.action = follower.joints()
        self.expert_hz, self.rate_hz = expert_hz, rate_hz

    def start(self) -> SimulatedPiperLeader:
        self._start_node("sim-leader")
        return self

    def stop(self) -> None:
        self._stop_node()

    def _run(self) -> None:
        next_plan = next_send = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_plan:
                with self.follower.lock:
                    self.action = self.expert.act(self.follower.env).astype(np.float64)
                next_plan += 1.0 / self.expert_hz
            mdeg = [proto.rad_to_mdeg(v) for v in self.action[:6] - self.offset]
            frames = proto.joint_frames(mdeg, proto.JOINT_CTRL)
            frames.append((proto.GRIPPER_CTRL, proto.pack_gripper_ctrl(round(self.action[6] * 1e6), 1000, 0x01)))
            if not self._send(frames):
                return
            next_send += 1.0 / self.rate_hz
            time.sleep(max(0.0, min(next_send, next_plan) - time.monotonic()))


class PiperXLeader(Teleoperator):
    config_class = PiperXLeaderConfig
    name = "piperx_leader"

    def __init__(self, config: PiperXLeaderConfig):
        super().__init__(config)
        self.config = config
        self._sdk: Any = None
        self._sim: SimulatedPiperLeader | None = None
        self._offset = zero_offset(config.firmware_zero)

    @property
    def action_features(self) -> dict[str, type]:
        return {f"{m}.pos": float for m in MOTORS}

    @property
    def feedback_features(self) -> dict[str, type]:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._sdk is not None

    @property
    def is_calibrated(self) -> bool:
        return True  # the zero offset comes from --teleop.firmware_zero, as for the follower

    def calibrate(self) -> None:
        """Nothing to measure: the leader reports targets in the firmware's zero (``firmware_zero``)."""

    def configure(self) -> None:
        """The leader is configured on the arm itself (teach / master mode); nothing is sent to it."""

    def connect(self, calibrate: bool = True) -> None:
        cfg = self.config
        if cfg.sim_expert:  # the follower's simulated arm: started here if the robot is not connected yet
            self._follower = acquire_sim_arm(cfg.follower_channel, cfg.variant, cfg.sim_task, cfg.firmware_zero)
            self._sim = SimulatedPiperLeader(cfg.can_channel, self._follower, cfg.firmware_zero, cfg.expert_hz,
                                             seed=cfg.seed).start()  # fmt: skip
        self._sdk = open_sdk(cfg.can_channel, cfg.can_interface, cfg.firmware_zero)
        deadline = time.monotonic() + 3.0
        while self._age() > cfg.stale_after_s:
            if time.monotonic() > deadline:
                self.disconnect()
                raise ConnectionError(
                    f"No control frames from a PiPER leader on {cfg.can_channel!r}: is the leader arm in teach / "
                    "master mode and on this channel?"
                )
            time.sleep(0.01)

    def _age(self) -> float:
        return time.time() - float(self._sdk.GetArmJointCtrl().time_stamp or 0.0)

    def get_action(self) -> dict[str, float]:
        if self._sdk is None:
            from lerobot.utils.errors import DeviceNotConnectedError

            raise DeviceNotConnectedError(f"{self} is not connected")
        if self._age() > self.config.stale_after_s:
            raise ConnectionError(
                f"The PiPER leader on {self.config.can_channel!r} stopped sending ({self._age():.2f} s)"
            )
        jc = self._sdk.GetArmJointCtrl().joint_ctrl
        q = np.array([proto.mdeg_to_rad(getattr(jc, f"joint_{i}")) for i in range(1, 7)]) + self._offset
        grip = self._sdk.GetArmGripperCtrl().gripper_ctrl.grippers_angle / 1e6
        return {f"{m}.pos": float(v) for m, v in zip(MOTORS, np.r_[q, grip], strict=True)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """No force feedback on the PiPER leader."""

    def disconnect(self) -> None:
        if self._sdk is not None:
            self._sdk.DisconnectPort()
            self._sdk = None
        if self._sim is not None:
            self._sim.stop()
            self._sim = None
            release_sim_arm(self._follower)
