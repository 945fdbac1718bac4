"""``PiperXRobot``: LeRobot's ``Robot`` for an AgileX PiPER / PiPER X on the official ``piper-sdk``.

- ``connect`` opens CAN, waits for feedback, refuses a faulted arm, enables the motors and sets position mode
  — it sends **no motion** (enabling holds the current pose); ``disconnect`` holds, then disables only if the arm
  rests near ``rest_pose`` (a disabled PiPER falls under gravity), and is idempotent.
- Units are the sim's: joints in rad in the model's zero, gripper opening in m. The firmware's zero differs
  (2° on j2 / j3 for firmware ≥ S-V1.6-3); the offset is the calibration (``lerobot-calibrate``), stored as
  LeRobot ``MotorCalibration`` (``homing_offset`` in 0.001°, model = firmware + offset).
- Every action passes :class:`~lerobot_rl2.robot.safety.ActionLimiter` (finite check, joint limits, max step per
  tick); ``send_action`` returns what was sent.
- A watchdog thread holds position when commands stop (``watchdog_timeout_s``), and on CAN feedback loss or an
  arm fault holds and latches a clear error that the next ``get_observation`` / ``send_action`` raises (logged once).
"""

from __future__ import annotations

import logging
import threading
import time
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.cameras import make_cameras_from_configs
from lerobot.motors import MotorCalibration
from lerobot.robots.robot import Robot

from lerobot_rl2.robot import protocol as proto
from lerobot_rl2.robot.config_piperx import PiperXRobotConfig
from lerobot_rl2.robot.safety import ActionLimiter, UnsafeActionError
from lerobot_rl2.robot.sim_arm import SimulatedPiperArm, acquire_sim_arm, release_sim_arm, zero_offset
from lerobot_rl2.sim.scene import GRIPPER_STROKE, JOINT_LIMITS

logger = logging.getLogger(__name__)

JOINTS = tuple(f"joint_{i}" for i in range(1, 7))
MOTORS = (*JOINTS, "gripper")


class PiperXError(RuntimeError):
    """The arm cannot be driven safely (CAN loss, arm fault, no feedback); it was told to hold position."""


def open_sdk(channel: str, interface: str, firmware_zero: str) -> Any:
    """A fresh, connected ``piper_sdk.C_PiperInterface_V2`` on ``channel`` (python-can ``interface``)."""
    from piper_sdk import C_PiperInterface_V2

    if interface == "socketcan":
        state = Path(f"/sys/class/net/{channel}/operstate")
        if not state.is_file() or state.read_text().strip() not in ("up", "unknown"):
            raise ConnectionError(
                f"CAN interface {channel!r} is missing or down. Plug in the USB-CAN adapter and run "
                f"`sudo ip link set {channel} up type can bitrate 1000000` (see the README), or pass the right channel."
            )
    # piper-sdk caches one interface per channel and ignores new arguments: start from a fresh one
    C_PiperInterface_V2._instances.pop(channel, None)
    sdk = C_PiperInterface_V2(channel, judge_flag=False, can_auto_init=False,
                              dh_is_offset=1 if firmware_zero == "new" else 0)  # fmt: skip
    sdk.CreateCanBus(channel, bustype=interface, judge_flag=False)
    sdk.ConnectPort()
    return sdk


class PiperXRobot(Robot):
    config_class = PiperXRobotConfig
    name = "piperx"

    def __init__(self, config: PiperXRobotConfig):
        super().__init__(config)
        self.config = config
        self.cameras = make_cameras_from_configs(config.cameras)
        self._sdk: Any = None
        self._sim: SimulatedPiperArm | None = None
        self._connected = False
        self._fault: PiperXError | None = None
        self._lock = threading.RLock()
        self._last_command_t = 0.0
        self._held = True  # nothing commanded yet
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self.limiter: ActionLimiter | None = None

    # -------------------------------------------------------------------------------- features
    @property
    def _motors_ft(self) -> dict[str, type]:
        return {f"{m}.pos": float for m in MOTORS}

    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        cams = {k: (c.height, c.width, 3) for k, c in self.config.cameras.items()}
        return {**self._motors_ft, **cams}

    @cached_property
    def action_features(self) -> dict[str, type]:
        return self._motors_ft

    @property
    def is_connected(self) -> bool:
        return self._connected and all(c.is_connected for c in self.cameras.values())

    # ----------------------------------------------------------------------------- calibration
    @property
    def offsets(self) -> np.ndarray:
        """Model angle − firmware angle per joint (rad), from the calibration."""
        return np.array([proto.mdeg_to_rad(self.calibration[j].homing_offset) for j in JOINTS])

    @property
    def joint_limits(self) -> np.ndarray:
        """(6, 2) model-frame limits: the variant's table, intersected with the same table in the firmware's frame
        shifted by the zero offset (so no command can exceed the firmware's own limits either)."""
        lim = JOINT_LIMITS[self.config.variant]
        off = self.offsets if self.is_calibrated else zero_offset(self.config.firmware_zero)
        return np.stack([np.maximum(lim[:, 0], lim[:, 0] + off), np.minimum(lim[:, 1], lim[:, 1] + off)], axis=1)

    @property
    def is_calibrated(self) -> bool:
        return all(j in self.calibration for j in JOINTS)

    def _default_calibration(self) -> dict[str, MotorCalibration]:
        off = zero_offset(self.config.firmware_zero)
        lim = JOINT_LIMITS[self.config.variant]
        return {
            j: MotorCalibration(id=i + 1, drive_mode=0, homing_offset=proto.rad_to_mdeg(off[i]),
                                range_min=proto.rad_to_mdeg(lim[i, 0]), range_max=proto.rad_to_mdeg(lim[i, 1]))
            for i, j in enumerate(JOINTS)
        }  # fmt: skip

    def calibrate(self) -> None:
        """Store the zero offset of ``--robot.firmware_zero`` (no motion). To use a measured offset, edit
        ``homing_offset`` (0.001°, model = firmware + offset) in the calibration file."""
        self.calibration = self._default_calibration()
        self._save_calibration()
        logger.info("piperx calibration (firmware zero %r) saved to %s", self.config.firmware_zero,
                    self.calibration_fpath)  # fmt: skip

    # ------------------------------------------------------------------------------- connection
    def connect(self, calibrate: bool = True) -> None:
        if self._connected:
            raise PiperXError(f"{self} is already connected")
        if not self.is_calibrated and calibrate:
            self.calibrate()
        elif not self.is_calibrated:  # e.g. lerobot-calibrate connects first, then calls calibrate()
            self.calibration = self._default_calibration()
            logger.warning("%s: no calibration file yet; using the %r firmware zero until calibrate() saves it",
                           self, self.config.firmware_zero)  # fmt: skip
        cfg = self.config
        if cfg.sim_arm:
            self._sim = acquire_sim_arm(cfg.can_channel, cfg.variant, cfg.sim_task, cfg.firmware_zero)
        try:
            self._open_bus()
            self._wait_for_feedback()
            self._check_arm_status(raise_=True)
            measured = self._measured()
            self.limiter = ActionLimiter(self.joint_limits, (0.0, GRIPPER_STROKE), cfg.max_relative_target,
                                         cfg.max_gripper_step)  # fmt: skip
            self.limiter.reset(measured)
            self.configure()
            self._enable()
            for cam in self.cameras.values():
                cam.connect()
        except Exception:
            self._close_bus()
            raise
        self._fault, self._held, self._connected = None, True, True
        self._stop.clear()
        self._watchdog = threading.Thread(target=self._watch, name=f"piperx-watchdog-{cfg.can_channel}", daemon=True)
        self._watchdog.start()
        logger.info("%s connected on %s (%s), joints %s", self, cfg.can_channel, cfg.can_interface,
                    np.round(measured, 3).tolist())  # fmt: skip

    def configure(self) -> None:
        """CAN control, joint moves at ``speed_percent``, MIT mode only if asked (no motion)."""
        self._sdk.MotionCtrl_2(0x01, 0x01, self.config.speed_percent, 0xAD if self.config.mit_mode else 0x00)

    def _open_bus(self) -> None:
        cfg = self.config
        self._sdk = open_sdk(cfg.can_channel, cfg.can_interface, cfg.firmware_zero)

    def _close_bus(self) -> None:
        if self._sdk is not None:
            self._sdk.DisconnectPort()
            self._sdk = None
        if self._sim is not None:
            release_sim_arm(self._sim)
            self._sim = None

    def _feedback_age(self) -> float:
        return time.time() - float(self._sdk.GetArmJointMsgs().time_stamp or 0.0)

    def _wait_for_feedback(self) -> None:
        deadline = time.monotonic() + self.config.connect_timeout_s
        while self._feedback_age() > self.config.feedback_timeout_s:
            if time.monotonic() > deadline:
                raise ConnectionError(
                    f"No joint feedback from the arm on {self.config.can_channel!r} within "
                    f"{self.config.connect_timeout_s} s: is it powered on, is the CAN cable on the arm's port, is the "
                    "bitrate 1000000? (A virtual channel needs --robot.sim_arm=true or your own responder.)"
                )
            time.sleep(0.01)

    def _enable(self) -> None:
        deadline = time.monotonic() + self.config.connect_timeout_s
        while not self._sdk.EnablePiper():  # True once all six drivers report enabled
            if time.monotonic() > deadline:
                raise PiperXError(
                    f"The arm on {self.config.can_channel!r} did not enable within {self.config.connect_timeout_s} s "
                    f"(driver enable status {self._sdk.GetArmEnableStatus()}): check the e-stop and power."
                )
            time.sleep(0.01)

    def _check_arm_status(self, raise_: bool = False) -> str | None:
        s = self._sdk.GetArmStatus().arm_status
        status, err = int(s.arm_status), int(s.err_code)
        if status == proto.ARM_NORMAL and not err:
            return None
        what = [proto.ARM_STATUS_NAMES.get(status, f"status 0x{status:02x}")] if status != proto.ARM_NORMAL else []
        msg = (f"arm on {self.config.can_channel!r} reports a fault: {', '.join(what + proto.describe_err_code(err))}. "
               "Clear it (move the arm out of the fault, then power-cycle or reset it) before driving it.")  # fmt: skip
        if raise_:
            raise PiperXError(msg)
        return msg

    def disconnect(self) -> None:
        """Hold, disable if resting, close CAN and cameras. Safe to call twice."""
        if not self._connected and self._sdk is None:
            return
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=2)
            self._watchdog = None
        try:
            if self._sdk is not None and self._feedback_age() <= self.config.feedback_timeout_s:
                self._hold()
                q = self._measured()[:6]
                resting = np.abs(q - np.asarray(self.config.rest_pose)).max() <= self.config.rest_tolerance
                if self.config.disable_on_disconnect and resting:
                    self._sdk.DisablePiper()
                elif self.config.disable_on_disconnect:
                    logger.warning(
                        "%s: not at its rest pose (max %.2f rad away), so left enabled holding position — a disabled "
                        "PiPER falls. Move it to rest_pose and disconnect again, or support it before powering off.",
                        self, float(np.abs(q - np.asarray(self.config.rest_pose)).max()))  # fmt: skip
        finally:
            for cam in self.cameras.values():
                if cam.is_connected:
                    cam.disconnect()
            self._close_bus()
            self._connected = False
        logger.info("%s disconnected", self)

    # ---------------------------------------------------------------------------------- state
    def _measured(self) -> np.ndarray:
        """(7,) model-frame joints (rad) and gripper opening (m) from the latest feedback."""
        js = self._sdk.GetArmJointMsgs().joint_state
        fw = np.array([proto.mdeg_to_rad(getattr(js, f"joint_{i}")) for i in range(1, 7)])
        grip = self._sdk.GetArmGripperMsgs().gripper_state.grippers_angle / 1e6
        return np.r_[fw + self.offsets, grip]

    def _raise_if_faulted(self) -> None:
        if not self._connected:
            from lerobot.utils.errors import DeviceNotConnectedError

            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first")
        if self._fault is not None:
            raise self._fault

    def get_observation(self) -> dict[str, Any]:
        self._raise_if_faulted()
        q = self._measured()
        obs: dict[str, Any] = {f"{m}.pos": float(v) for m, v in zip(MOTORS, q, strict=True)}
        for key, cam in self.cameras.items():
            obs[key] = cam.async_read()
        return obs

    # ---------------------------------------------------------------------------------- commands
    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        """Absolute targets ``joint_i.pos`` (rad) and ``gripper.pos`` (m); returns the (clamped) command sent."""
        self._raise_if_faulted()
        missing = [f"{m}.pos" for m in MOTORS if f"{m}.pos" not in action]
        if missing:
            raise UnsafeActionError(f"action lacks {missing}; a piperx action has {list(self.action_features)}")
        extra = sorted(set(action) - {f"{m}.pos" for m in MOTORS})
        if extra:  # a policy or teleop for another robot: refuse rather than drop what it meant to command
            raise UnsafeActionError(f"action has keys this arm does not take: {extra}; a piperx action has exactly "
                                    f"{list(self.action_features)} (nothing was sent)")  # fmt: skip
        target = [_scalar(action[f"{m}.pos"], f"{m}.pos") for m in MOTORS]
        with self._lock:
            if self._held:  # after connect / a watchdog hold: start from where the arm is
                self.limiter.reset(self._measured())
            cmd = self.limiter(target)  # raises on NaN / inf before anything is sent
            self._command(cmd)
            self._last_command_t, self._held = time.monotonic(), False
        return {f"{m}.pos": float(v) for m, v in zip(MOTORS, cmd, strict=True)}

    def _command(self, cmd: np.ndarray) -> None:
        cfg = self.config
        fw = cmd[:6] - self.offsets
        self._sdk.MotionCtrl_2(0x01, 0x01, cfg.speed_percent, 0xAD if cfg.mit_mode else 0x00)
        self._sdk.JointCtrl(*[proto.rad_to_mdeg(v) for v in fw])
        effort = round(min(max(cfg.gripper_effort, 0.0), 5.0) * 1000)
        self._sdk.GripperCtrl(round(cmd[6] * 1e6), effort, 0x01, 0)

    def _hold(self) -> np.ndarray:
        """Command the measured position (no motion): what the arm does when commands stop. Returns the command.

        The arm lags its target, so this command may sit more than one limiter step from the previous one; it is
        where the arm is, and the next ``send_action`` moves at most one step from it."""
        with self._lock:
            q = self._measured()
            cmd = np.r_[np.clip(q[:6], *self.joint_limits.T), np.clip(q[6], 0.0, GRIPPER_STROKE)]
            self._command(cmd)
            self._held = True
        return cmd

    def _watch(self) -> None:
        cfg = self.config
        period = min(cfg.watchdog_s, cfg.feedback_timeout_s) / 4
        while not self._stop.wait(period):
            if self._fault is not None:
                continue  # latched: one hold, one log line, the next call raises
            if self._feedback_age() > cfg.feedback_timeout_s:
                self._latch(PiperXError(
                    f"CAN feedback from the arm on {cfg.can_channel!r} stopped (none for {self._feedback_age():.2f} s "
                    f"> {cfg.feedback_timeout_s} s): cable, power or adapter lost. Commanded a hold at the last "
                    "measured position; reconnect once the bus is back."
                ))  # fmt: skip
                continue
            fault = self._check_arm_status()
            if fault is not None:
                self._latch(PiperXError(fault))
            elif not self._held and time.monotonic() - self._last_command_t > cfg.watchdog_s:
                self._hold()
                logger.warning("%s: no command for %.2f s: holding position", self, cfg.watchdog_s)

    def _latch(self, err: PiperXError) -> None:
        self._fault = err
        logger.error("%s: %s", self, err)
        try:
            self._hold()
        except Exception as e:  # the bus may be gone: the arm's own firmware then holds its last target
            logger.error("%s: hold command failed too: %s", self, e)


def _scalar(value: Any, key: str) -> float:
    """One joint target as a float; an array of one element is one, anything else an error (nothing is sent)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise UnsafeActionError(f"action[{key!r}] must be a number (rad; m for the gripper), got {value!r} (nothing "
                                "was sent)") from None  # fmt: skip
    if arr.size != 1:
        raise UnsafeActionError(f"action[{key!r}] must be one number, got an array of shape {arr.shape} (nothing was "
                                "sent)")  # fmt: skip
    return float(arr.reshape(-1)[0])
