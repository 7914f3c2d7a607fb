"""The acceleration tilt of the device filter, predicted from the body's path (body.tilt), against the real filter."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orient2_core.body.tilt import FILTER_ACC_TAU_S, TILT_FILTER, acceleration_tilt, remove_acceleration_tilt
from orient2_core.device.eeprom import DeviceConfig
from orient2_core.device.filter import FilterParams, estimate_orientation
from orient2_core.device.motion import MotionTrack
from orient2_core.model import frames, quat

RATE_HZ = 256.0


def _deg(q: np.ndarray) -> np.ndarray:
    return np.degrees(quat.angle_between(q, quat.identity()))


def _run_path(t: np.ndarray, speed_m_s: float = 3.0, ramp_s: float = 1.2, start_s: float = 2.0,
              stop_s: float = 7.0) -> np.ndarray:
    """North position (m) of a body that stands, speeds up to ``speed_m_s`` in ``ramp_s`` (smoothstep), runs, and
    slows down to a stop at ``stop_s``: a 3 m/s run as the generated clips start and end one."""
    up = np.clip((t - start_s) / ramp_s, 0, 1)
    down = np.clip((stop_s - t) / ramp_s, 0, 1)
    v = speed_m_s * np.minimum(up * up * (3 - 2 * up), down * down * (3 - 2 * down))
    return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])


def test_the_model_is_the_device_filters() -> None:
    assert FILTER_ACC_TAU_S == FilterParams().tau_acc_s
    assert TILT_FILTER == DeviceConfig().filter_preset


def test_the_device_filter_leans_as_predicted_and_removing_it_straightens_it() -> None:
    """A level device carried on a run (perfect sensors, so only the accelerometer's equivalence of tilt and
    acceleration acts): the real filter leans by up to ~3.7°; the prediction from the path alone removes it."""
    t = np.arange(round(10.0 * RATE_HZ)) / RATE_HZ
    pos_ned = np.zeros((t.size, 3))
    pos_ned[:, 0] = _run_path(t)
    track = MotionTrack(t, np.tile(quat.identity(), (t.size, 1)), pos_ned)
    s = track.evaluate(t)
    tilt_yup = acceleration_tilt(frames.convert_vectors(frames.YUP_FROM_NED, pos_ned), RATE_HZ)
    tilt_ned = frames.change_basis(frames.NED_FROM_YUP, tilt_yup)
    # the model exactly: inclination = the low-passed specific force's direction (without the motion-phase bias
    # estimation, which takes part of the lean's corrections for gyro bias and so leans ~10 % further)
    q = estimate_orientation(s.gyr_rad_s, s.acc_m_s2, s.mag_ut, RATE_HZ, FilterParams(bias_est=False))
    lean = np.degrees(quat.angle_between(q, s.q))
    assert lean.max() > 3.0 and lean[t < 2.0].max() < 0.01
    np.testing.assert_allclose(_deg(tilt_ned), lean, atol=0.05)
    straight = quat.multiply(quat.conjugate(tilt_ned), q)
    assert np.degrees(quat.angle_between(straight, s.q)).max() < 0.05
    # the default filter: most of it
    q = estimate_orientation(s.gyr_rad_s, s.acc_m_s2, s.mag_ut, RATE_HZ)
    lean = np.degrees(quat.angle_between(q, s.q))
    straight = np.degrees(quat.angle_between(quat.multiply(quat.conjugate(tilt_ned), q), s.q))
    assert lean.max() > 3.5 and straight.max() < 0.15 * lean.max() and straight.mean() < 0.15 * lean.mean()
    # speeding up northwards leans the estimate about the east axis (a pitch), never in heading
    axis = quat.to_rotvec(tilt_ned[np.argmax(lean)])
    assert abs(axis[1]) > 0.99 * np.linalg.norm(axis)


def test_no_lean_at_rest_or_at_constant_speed_and_the_whole_body_turns() -> None:
    n = 600
    still = np.tile([0.3, 1.0, -2.0], (n, 1))
    np.testing.assert_allclose(_deg(acceleration_tilt(still, 60.0)), 0.0, atol=1e-9)
    # long after a start the lean decays (the low-pass forgets the speed change): at constant speed none is left
    t = np.arange(4000) / 60.0
    cruise = np.stack([np.zeros_like(t), np.ones_like(t), _run_path(t, stop_s=1e9)], axis=1)
    assert _deg(acceleration_tilt(cruise, 60.0))[-60:].max() < 0.02
    rotations = np.tile(quat.identity(), (t.size, 3, 1))
    translations = np.zeros((t.size, 3, 3))
    translations[:, 0] = cruise / 0.01  # centimetres
    remove_acceleration_tilt(rotations, translations, 60.0, 0.01)
    assert _deg(rotations[:, 0]).max() > 3.0  # the root (the whole body) turned back
    np.testing.assert_array_equal(rotations[:, 1:], np.tile(quat.identity(), (t.size, 2, 1)))


def test_a_simulated_run_bakes_straighter_and_the_cli_can_keep_the_lean(tmp_path) -> None:
    """Through the whole simulated chain (devices, radio, host): the recorder journals the devices' filter (asked
    over the link), so bake takes the lean off by default; ``--no-tilt`` keeps it (the same as ``tilt=False``)."""
    from orient2_core.body.bake import bake
    from orient2_core.body.take import read_take
    from orient2_core.cli import main
    from orient2_core.formats.bvh import read_bvh
    from orient2_core.sim.gait import locomotion
    from orient2_core.sim.simulation import fidelity, simulate_take

    skeleton = read_bvh(Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh").skeleton
    clip = locomotion(skeleton, "run")
    cap = simulate_take(clip, tmp_path / "run.o2take", loss=0.0)
    take = read_take(tmp_path / "run.o2take")
    assert take.meta["device_filter"] == TILT_FILTER
    auto, kept = bake(take, fps=clip.rate_hz), bake(take, fps=clip.rate_hz, tilt=False)
    straight = fidelity(clip, auto.animation, cap.mapping).rot_mean_deg
    leaning = fidelity(clip, kept.animation, cap.mapping).rot_mean_deg
    assert leaning > 1.5 and straight < 0.5 * leaning
    assert main(["bake", str(tmp_path / "run.o2take"), "--to", str(tmp_path / "kept.bvh"), "--fps", "60",
                 "--no-tilt"]) == 0
    cli = read_bvh(tmp_path / "kept.bvh")
    assert np.degrees(quat.angle_between(cli.rotations[:, 0], kept.animation.rotations[:, 0])).max() < 0.01


def test_the_recorder_names_the_devices_filter_over_the_link() -> None:
    """``record`` journals ``device_filter`` from the devices' own configuration: the firmware devices answer
    ``filter_preset``; mixed presets or devices that cannot say (the emulator's replay devices) give none."""
    from orient2_core.host.capture import device_filter
    from orient2_core.host.network import Network
    from orient2_core.link.basestation import Basestation, simulated_network

    clip = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"
    with Basestation(simulated_network(3, motion=clip, seed=3)) as bs, Network.open(bs.path) as net:
        assert device_filter(net, [1, 2, 3]) == TILT_FILTER
        net.set_config(2, "filter_preset", "paper")
        assert device_filter(net, [1, 2, 3]) is None
        assert device_filter(net, [2]) == "paper"
    with Basestation(simulated_network(2, seed=3)) as bs, Network.open(bs.path) as net:
        assert device_filter(net, [1, 2]) is None


def test_a_take_started_mid_walk_starts_from_the_walk_not_from_rest() -> None:
    """Record pressed while the subject walks (no stance just before): the filters had settled on the walk, so a
    steady walk with its stride's speed ripple leans nothing; the rest assumption would invent a start transient."""
    rate = 60.0
    t = np.arange(600) / rate
    stride_hz = 1.8  # a 1.4 m/s walk's forward speed swings ±0.15 m/s at the step rate
    north = 1.4 * t + 0.15 / (2 * np.pi * stride_hz) * (1 - np.cos(2 * np.pi * stride_hz * t))
    walk = np.stack([np.full_like(t, 0.5), np.ones_like(t), north + 12.0], axis=1)
    steady = _deg(acceleration_tilt(walk, rate, at_rest=False))
    from_rest = _deg(acceleration_tilt(walk, rate))
    assert steady.max() < 0.1 and from_rest.max() > 1.5, (steady.max(), from_rest.max())  # 0.03° vs 1.8°
    # a take that does start from standing is unchanged by the steady start (its first second's mean velocity ≈ 0)
    run = np.stack([np.zeros_like(t), np.ones_like(t), _run_path(t, start_s=1.5)], axis=1)
    np.testing.assert_allclose(_deg(acceleration_tilt(run, rate, at_rest=False)), _deg(acceleration_tilt(run, rate)),
                               atol=0.05)
