"""``--robot.type=piperx`` on piper-sdk against the MuJoCo-backed simulated arm on python-can's virtual bus:
round trip, no motion on connect, fuzzed safety, watchdog, CAN loss, faults, lerobot-record and lerobot-rollout."""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import sys
import time
from unittest import mock

import numpy as np
import pytest

pytest.importorskip("piper_sdk")

from lerobot_rl2.robot import (
    PiperXError,
    PiperXRobot,
    PiperXRobotConfig,
    PiperXSimCameraConfig,
    UnsafeActionError,
)
from lerobot_rl2.robot.piperx import MOTORS
from lerobot_rl2.robot.sim_arm import SimulatedPiperArm, acquire_sim_arm, release_sim_arm
from lerobot_rl2.sim.scene import GRIPPER_STROKE, HOME

_channels = itertools.count()
TASK = "put the red cube in the toolbox"


def _channel() -> str:
    return f"vpiper{next(_channels)}"


def _cams(ch: str, size: int = 32) -> str:
    """--robot.cameras for the simulated arm on ``ch`` (front and wrist, as the sim env)."""
    one = "{c}: {{type: piperx_sim, camera: {c}, can_channel: {ch}, width: {s}, height: {s}, fps: 10}}"
    return "{" + ", ".join(one.format(c=c, ch=ch, s=size) for c in ("front", "wrist")) + "}"


@pytest.fixture
def robot(tmp_path):
    ch = _channel()
    cams = {c: PiperXSimCameraConfig(camera=c, can_channel=ch, width=32, height=32, fps=10) for c in ("front", "wrist")}
    r = PiperXRobot(PiperXRobotConfig(id="sim", calibration_dir=tmp_path / "calib", can_channel=ch,
                                      can_interface="virtual", sim_arm=True, cameras=cams))  # fmt: skip
    yield r
    r.disconnect()


def _vec(d: dict) -> np.ndarray:
    return np.array([d[f"{m}.pos"] for m in MOTORS])


def _act(v) -> dict:
    return {f"{m}.pos": float(x) for m, x in zip(MOTORS, v, strict=True)}


# The simulated arm steps its physics in real time on cores that CI shares with other test workers: the rollouts
# below give the CAN-loss timeout headroom (its own test above runs it at the default), so a late physics tick is not
# taken for a lost bus. The watchdog keeps its default: its holds are accounted for by _assert_limited.
SHARED_CPU = "--robot.feedback_timeout_s=5"


@contextlib.contextmanager
def _recording_holds():
    """Yield the joint commands of the driver's own holds (a watchdog hold, the disconnect's), in order."""
    holds, hold = [], PiperXRobot._hold

    def recorded(robot):
        cmd = hold(robot)
        holds.append(cmd[:6].copy())
        return cmd

    with mock.patch.object(PiperXRobot, "_hold", recorded):
        yield holds


def _assert_limited(bus: list[np.ndarray], holds: list[np.ndarray], step: float = 0.05) -> None:
    """Every joint command on the bus moved at most ``step`` from the one before it, unless it is one of the driver's
    holds: the measured position, which the lagging arm may leave more than a step behind its last target."""
    bus = np.asarray(bus)
    jumps = np.flatnonzero(np.abs(np.diff(bus, axis=0)).max(axis=1) > step + 1e-5) + 1
    for i in jumps:
        assert any(np.allclose(bus[i], h, atol=1e-4) for h in holds), (
            f"bus command {i} moved {np.abs(bus[i] - bus[i - 1]).max():.4f} rad past the limiter's {step} and is no "
            f"hold ({len(holds)} holds)"
        )


def test_connect_does_not_move_then_round_trip_matches_the_commanded_joints(robot):
    robot.connect()
    sim = robot._sim
    time.sleep(0.3)
    assert sim.joint_commands == [] and sim.gripper_commands == []  # connect sends no target
    assert (7, 0x02) in sim.enable_commands and sim.enabled.all()
    obs = robot.get_observation()
    np.testing.assert_allclose(_vec(obs)[:6], HOME, atol=2e-3)  # model zero: the firmware's 2° on j2/j3 undone
    assert obs["front"].shape == (32, 32, 3) and obs["front"].std() > 0  # a rendered scene, not a blank
    goal = _vec(obs) + np.r_[0.15, 0.1, -0.12, 0.05, -0.1, 0.2, -0.02]
    for _ in range(40):
        sent = _vec(robot.send_action(_act(goal)))
        time.sleep(0.05)
    np.testing.assert_allclose(sent, goal, atol=1e-9)  # reached the goal in steps of <= 0.05 rad
    time.sleep(0.5)
    np.testing.assert_allclose(_vec(robot.get_observation()), goal, atol=0.01)
    np.testing.assert_allclose(sim.joint_commands[-1], goal[:6], atol=1e-5)  # what arrived on the bus, model frame
    assert sim.target[1] == pytest.approx(goal[1], abs=1e-5)
    raw_j2 = robot._sdk.GetArmJointMsgs().joint_state.joint_2 / 1000.0  # firmware frame, degrees
    assert raw_j2 == pytest.approx(np.degrees(robot.get_observation()["joint_2.pos"]) - 2.0, abs=0.01)


def test_ten_thousand_fuzzed_actions_never_leave_the_limits_or_the_step(robot):
    # only the limiter under test: no watchdog hold in between, and no CAN-loss latch when piper-sdk's reader falls
    # behind its own echo (~2,500 commands/s here, far above a real control rate; the loss latch has its own test)
    robot.config.watchdog_timeout_s = robot.config.feedback_timeout_s = 30.0
    robot.connect()
    sim = robot._sim
    rng = np.random.default_rng(0)
    specials = [np.nan, np.inf, -np.inf, 1e30, -1e30, 1e308]
    n_rejected = n_sent = n_nonfinite = 0
    sent = []
    for i in range(10_000):
        a = rng.normal(0, 3, 7) * rng.choice([0.01, 1, 100])
        if i % 7 == 0:
            a[rng.integers(7)] = specials[rng.integers(len(specials))]
        n_nonfinite += not np.all(np.isfinite(a))
        try:
            sent.append(_vec(robot.send_action(_act(a))))
            n_sent += 1
        except UnsafeActionError as e:
            assert "non-finite" in str(e) and not np.all(np.isfinite(a))
            n_rejected += 1
    assert n_rejected == n_nonfinite > 500  # NaN / inf refused; huge finite values clamped and sent
    deadline = time.monotonic() + 20
    while len(sim.joint_commands) < n_sent and time.monotonic() < deadline:
        time.sleep(0.05)
    bus = np.array(sim.joint_commands)
    assert len(bus) == n_sent  # every accepted action arrived, no other target was sent
    lim = robot.joint_limits
    q = 1e-5  # 0.001° quantization on the wire
    assert np.all(bus >= lim[:, 0] - q) and np.all(bus <= lim[:, 1] + q)
    assert np.abs(np.diff(bus, axis=0)).max() <= robot.config.max_relative_target + q
    grip = np.array(sim.gripper_commands)
    assert len(grip) == n_sent and grip.min() >= 0 and grip.max() <= GRIPPER_STROKE + 1e-6
    assert np.abs(np.diff(grip)).max() <= robot.config.max_gripper_step + 1e-6
    np.testing.assert_allclose(bus[-1], sent[-1][:6], atol=q)


def test_malformed_actions_are_refused_and_nothing_is_sent(robot):
    """An extra key (an action meant for another robot), an array or a string as a joint value: refused before
    the bus, each naming the key."""
    robot.connect()
    sim = robot._sim
    time.sleep(0.3)
    before = len(sim.joint_commands)
    good = _act(np.zeros(7))
    for bad, msg in (
        ({**good, "joint_7.pos": 0.1}, r"keys this arm does not take: \['joint_7.pos'\]"),
        (
            {**good, "joint_2.pos": np.zeros(3)},
            r"action\['joint_2.pos'\] must be one number, got an "
            r"array of shape \(3,\)",
        ),
        ({**good, "gripper.pos": "open"}, r"action\['gripper.pos'\] must be a number .* got 'open'"),
    ):
        with pytest.raises(UnsafeActionError, match=msg):
            robot.send_action(bad)
    time.sleep(0.3)
    assert len(sim.joint_commands) == before  # nothing reached the bus
    sent = robot.send_action({**good, "joint_1.pos": np.array([0.01])})  # a one-element array is one number
    assert sent["joint_1.pos"] == pytest.approx(0.01)


def test_bus_silence_holds_and_raises_one_clear_error(robot, caplog):
    robot.connect()
    sim = robot._sim
    q0 = _vec(robot.get_observation())
    for _ in range(5):
        robot.send_action(_act(q0 + 0.02))
        time.sleep(0.05)
    n_before = len(sim.joint_commands)
    with caplog.at_level(logging.ERROR, logger="lerobot_rl2.robot.piperx"):
        sim.set_silent()
        time.sleep(robot.config.feedback_timeout_s + 0.6)
        for call in (robot.get_observation, lambda: robot.send_action(_act(q0))):
            with pytest.raises(PiperXError, match=r"CAN feedback .* stopped"):
                call()
        time.sleep(0.5)
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1, [r.getMessage() for r in errors]  # logged once, not every watchdog tick
    assert len(sim.joint_commands) == n_before + 1  # exactly one hold command, nothing after
    assert robot._watchdog.is_alive()
    robot.disconnect()
    robot.disconnect()  # idempotent
    from lerobot.utils.errors import DeviceNotConnectedError

    with pytest.raises(DeviceNotConnectedError):
        robot.get_observation()


def test_watchdog_holds_when_commands_stop(robot, caplog):
    robot.connect()
    sim = robot._sim
    q0 = _vec(robot.get_observation())
    robot.send_action(_act(q0 + np.r_[0.05, 0, 0, 0, 0, 0, 0]))
    with caplog.at_level(logging.WARNING, logger="lerobot_rl2.robot.piperx"):
        time.sleep(robot.config.watchdog_s + 0.5)
    assert any("holding position" in r.getMessage() for r in caplog.records)
    held = sim.joint_commands[-1]
    np.testing.assert_allclose(held, sim.joints()[:6], atol=0.01)  # the hold is where the arm is
    assert robot._held and robot._fault is None
    sent = _vec(robot.send_action(_act(q0 - 1.0)))  # driving resumes one step from the hold, not the last target
    np.testing.assert_allclose(sent[:6], held - 0.05, atol=1e-4)


def test_arm_fault_latches_and_disconnect_disables_only_at_rest(robot, tmp_path):
    robot.connect()
    sim = robot._sim
    sim.set_fault(0x07, err_code=1 << 9)  # collision, joint 2 angle limit
    time.sleep(0.3)
    with pytest.raises(PiperXError, match=r"collision.*joint 2 angle limit"):
        robot.get_observation()
    sim.set_fault(0x00, 0)
    robot.disconnect()
    time.sleep(0.1)
    assert (7, 0x01) not in sim.enable_commands and sim.enabled.all()  # away from rest: left enabled, holding


def test_disconnect_at_rest_disables_and_a_faulted_arm_is_refused_on_connect(tmp_path):
    ch = _channel()
    arm = acquire_sim_arm(ch, "piper", "cube_in_toolbox", "new")
    try:
        cfg = PiperXRobotConfig(id="sim", calibration_dir=tmp_path, can_channel=ch, can_interface="virtual",
                                sim_arm=True, rest_pose=tuple(HOME))  # fmt: skip
        r = PiperXRobot(cfg)
        r.connect()
        r.disconnect()
        time.sleep(0.1)  # the arm reads its bus every tick
        assert arm.enable_commands[-1] == (7, 0x01) and not arm.enabled.any()  # at rest: disabled
        arm.set_fault(0x01)  # emergency stop pressed
        r = PiperXRobot(cfg)
        with pytest.raises(PiperXError, match="emergency stop"):
            r.connect()
        assert not r.is_connected
    finally:
        release_sim_arm(arm)


def test_no_arm_and_no_can_interface_are_clear_errors(tmp_path):
    r = PiperXRobot(PiperXRobotConfig(id="x", calibration_dir=tmp_path, can_channel=_channel(),
                                      can_interface="virtual", connect_timeout_s=0.5))  # fmt: skip
    with pytest.raises(ConnectionError, match="No joint feedback"):
        r.connect()
    r = PiperXRobot(PiperXRobotConfig(id="x", calibration_dir=tmp_path, can_channel="can_rl2_missing"))
    with pytest.raises(ConnectionError, match="ip link set can_rl2_missing up type can bitrate 1000000"):
        r.connect()
    with pytest.raises(ValueError, match="can_interface=virtual"):
        PiperXRobotConfig(sim_arm=True)


def test_features_match_the_sim_env_and_calibration_is_lerobots(robot):
    from lerobot.envs.factory import make_env_config
    from lerobot.utils.feature_utils import hw_to_dataset_features

    feats = {**hw_to_dataset_features(robot.observation_features, "observation"),
             **hw_to_dataset_features(robot.action_features, "action")}  # fmt: skip
    env_cfg = make_env_config("piperx", image_size=32)
    for key, ft in env_cfg.features.items():
        mapped = env_cfg.features_map[key]
        assert tuple(feats[mapped]["shape"]) == tuple(ft.shape), mapped
    robot.connect()
    assert robot.calibration_fpath.is_file() and robot.calibration["joint_2"].homing_offset == 2000


def _run_cli(module, argv):
    with mock.patch.object(sys, "argv", argv):
        module.main()


def test_lerobot_calibrate_writes_the_zero_offset_without_moving(tmp_path):
    from lerobot.scripts import lerobot_calibrate

    ch = _channel()
    arm = acquire_sim_arm(ch, "piper", "cube_in_toolbox", "new")
    start = arm.joints()[:6].copy()
    try:
        _run_cli(lerobot_calibrate, ["lerobot-calibrate", "--robot.type=piperx", "--robot.id=arm1",
                                     f"--robot.calibration_dir={tmp_path}", f"--robot.can_channel={ch}",
                                     "--robot.can_interface=virtual", "--robot.sim_arm=true"])  # fmt: skip
        cal = json.loads((tmp_path / "arm1.json").read_text())
        assert [cal[f"joint_{i}"]["homing_offset"] for i in range(1, 7)] == [0, 2000, -2000, 0, 0, 0]
        # no motion: at most the disconnect's hold at the measured pose (whether the sim arm has read it off the
        # bus by now is a race), never another target
        assert len(arm.joint_commands) <= 1
        for c in arm.joint_commands:
            np.testing.assert_allclose(c, start, atol=1e-4)
    finally:
        release_sim_arm(arm)


def test_lerobot_record_with_the_leader_records_a_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.scripts import lerobot_record

    ch, lead = _channel(), _channel()
    arm = acquire_sim_arm(ch, "piper", "cube_in_toolbox", "new")  # kept to look at what arrived
    try:
        _run_cli(lerobot_record, [
            "lerobot-record", "--robot.type=piperx", "--robot.id=sim", f"--robot.calibration_dir={tmp_path / 'c'}",
            f"--robot.can_channel={ch}", "--robot.can_interface=virtual", "--robot.sim_arm=true",
            f"--robot.cameras={_cams(ch)}", "--teleop.type=piperx_leader", f"--teleop.can_channel={lead}",
            "--teleop.can_interface=virtual", "--teleop.sim_expert=true", f"--teleop.follower_channel={ch}",
            f"--teleop.calibration_dir={tmp_path / 'c'}", "--dataset.repo_id=local/piperx_rec",
            f"--dataset.root={tmp_path / 'rec'}", f"--dataset.single_task={TASK}", "--dataset.num_episodes=1",
            "--dataset.episode_time_s=2", "--dataset.reset_time_s=0", "--dataset.fps=10", "--dataset.video=false",
            "--dataset.push_to_hub=false", "--play_sounds=false",
        ])  # fmt: skip
        ds = LeRobotDataset("local/piperx_rec", root=tmp_path / "rec")
        assert 10 <= len(ds) <= 21 and ds.meta.total_episodes == 1
        assert ds.features["observation.state"]["shape"] == (7,) and ds.features["action"]["shape"] == (7,)
        assert ds[0]["observation.images.front"].shape == (3, 32, 32) and ds[0]["task"] == TASK
        actions = np.stack([ds[i]["action"].numpy() for i in range(len(ds))])
        assert np.abs(actions[-1, :6] - HOME).max() > 0.05  # the expert led the arm somewhere
        assert len(arm.joint_commands) >= len(ds)  # and every recorded action went over the bus
    finally:
        release_sim_arm(arm)


def test_rl2_policy_drives_the_simulated_arm_with_lerobot_rollout(tiny_base_dirs, tmp_path):
    from eval_helpers import save_rl2
    from lerobot.scripts import lerobot_rollout

    from lerobot_rl2 import RL2Config, RL2Policy

    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["smolvla"]), push_to_hub=False)
    cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 16, 2, 4
    ckpt = save_rl2(RL2Policy(cfg), tmp_path / "rl2")
    ch = _channel()
    arm = acquire_sim_arm(ch, "piper", "cube_in_toolbox", "new")
    try:
        with _recording_holds() as holds:
            _run_cli(lerobot_rollout, [
                "lerobot-rollout", "--strategy.type=base", f"--policy.path={ckpt}", "--policy.device=cpu",
                "--robot.type=piperx", "--robot.id=sim", f"--robot.calibration_dir={tmp_path / 'c'}",
                f"--robot.can_channel={ch}", "--robot.can_interface=virtual", "--robot.sim_arm=true",
                f"--robot.cameras={_cams(ch)}", SHARED_CPU, "--fps=10", "--duration=2", f"--task={TASK}",
            ])  # fmt: skip
        bus = list(arm.joint_commands)
        assert len(bus) >= 10  # the policy's actions reached the arm (then LeRobot returned it to its start)
        assert holds  # the disconnect held
        _assert_limited(bus, holds)  # through the safety limiter
        assert SimulatedPiperArm.registry[ch] is arm
    finally:
        release_sim_arm(arm)
    assert ch not in SimulatedPiperArm.registry


def test_rl2_policy_drives_the_simulated_arm_with_lerobot_rollout_rtc(tiny_base_dirs, tmp_path):
    """``--inference.type=rtc``: LeRobot's RTC engine plans in its thread and hands rl2 the executing chunk's leftover,
    which guides the composed flow (:mod:`lerobot_rl2.inference.rtc`)."""
    from eval_helpers import save_rl2
    from lerobot.scripts import lerobot_rollout

    from lerobot_rl2 import RL2Config, RL2Policy

    cfg = RL2Config(base_policy_path=str(tiny_base_dirs["pi0"]), mode="compose_always", push_to_hub=False)
    cfg.steering.hidden_dim, cfg.steering.num_critics, cfg.steering.flow_steps = 16, 2, 4
    cfg.sampling.num_prompts = 1
    ckpt = save_rl2(RL2Policy(cfg), tmp_path / "rl2")
    calls = []
    plan = RL2Policy.predict_action_chunk

    def recorded(policy, batch, **kwargs):
        calls.append((kwargs.get("inference_delay"), kwargs.get("prev_chunk_left_over"), policy.config.rtc_config))
        return plan(policy, batch, **kwargs)

    ch = _channel()
    arm = acquire_sim_arm(ch, "piper", "cube_in_toolbox", "new")
    try:
        with mock.patch.object(RL2Policy, "predict_action_chunk", recorded), _recording_holds() as holds:
            _run_cli(lerobot_rollout, [
                "lerobot-rollout", "--strategy.type=base", "--inference.type=rtc", "--inference.queue_threshold=6",
                "--inference.rtc.execution_horizon=4", f"--policy.path={ckpt}", "--policy.device=cpu",
                "--robot.type=piperx", "--robot.id=sim", f"--robot.calibration_dir={tmp_path / 'c'}",
                f"--robot.can_channel={ch}", "--robot.can_interface=virtual", "--robot.sim_arm=true",
                f"--robot.cameras={_cams(ch)}", SHARED_CPU, "--fps=10", "--duration=2", f"--task={TASK}",
            ])  # fmt: skip
        assert len(calls) >= 2 and calls[0][1] is None  # the first chunk has nothing to continue
        guided = [(d, prev) for d, prev, _ in calls[1:] if prev is not None]
        assert guided and all(prev.shape == (4, 7) for _, prev in guided)  # the leftover, cut to the horizon
        assert calls[0][2].execution_horizon == 4  # the engine's --inference.rtc.* reached the policy
        assert len(arm.joint_commands) >= 10
        _assert_limited(list(arm.joint_commands), holds)  # through the limiter
    finally:
        release_sim_arm(arm)
