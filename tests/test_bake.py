"""Baking: a take simulated from a clip bakes back to the clip frame for frame (same count, same times); resampling,
held samples, piecewise re-calibration, re-baking with another mapping, the CLI, and speed."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from humanoids import UNREAL, follow_the_rule, humanoid, random_motion

from orient2_core.body import bake as bake_module
from orient2_core.body.bake import bake, bake_file, output_times
from orient2_core.body.mapping import Mapping, save_mapping, suggest_mapping
from orient2_core.body.root_motion import root_trajectory
from orient2_core.body.stance import calibrate, stance_pose
from orient2_core.body.take import TakeWriter, read_take
from orient2_core.cli import main
from orient2_core.errors import MappingError
from orient2_core.formats.bvh import read_bvh
from orient2_core.formats.usd import read_usd
from orient2_core.model import frames, quat
from orient2_core.model.skeleton import Animation

RNG = np.random.default_rng(11)
STANCE_S = 0.5


def _source(anim: Animation, mapping: Mapping) -> Animation:
    """The clip as posing from the rest stance sees it (unmapped limb joints at identity, the trunk bent)."""
    return follow_the_rule(anim, mapping)


def _device_quats(anim: Animation, mapping: Mapping, offsets: np.ndarray, heading_rad: float = 0.0) -> np.ndarray:
    _, world = anim.forward_kinematics()
    h = quat.multiply(quat.from_axis_angle([0.0, 0.0, 1.0], heading_rad), frames.NED_FROM_YUP)
    return quat.multiply(quat.multiply(h, world[:, mapping.joint_indices(anim.skeleton)]), offsets)


def _simulate(path: Path, src: Animation, mapping: Mapping, offsets: np.ndarray, *, quat_dtype: str = "int16",
              missing_rate: float = 0.0, t0: float = 100.0, chunk: int = 13, heading_rad: float = 0.0,
              stance_frame: int | None = None) -> np.ndarray:
    """A take: STANCE_S of stance (the rest pose, or the clip's ``stance_frame``), then the clip; devices sample at
    the clip's rate on a clock starting at ``t0``. Returns the missing flags written."""
    n_stance = round(STANCE_S * src.rate_hz)
    rest = (Animation.rest(src.skeleton, n_stance, src.rate_hz) if stance_frame is None
            else src.select_frames([stance_frame] * n_stance))
    q = np.concatenate([_device_quats(rest, mapping, offsets, heading_rad),
                        _device_quats(src, mapping, offsets, heading_rad)])
    n, d = q.shape[:2]
    t = t0 + np.arange(n) / src.rate_hz
    missing = RNG.random((n, d)) < missing_rate
    with TakeWriter(path, mapping.device_ids, rate_hz=src.rate_hz, skeleton=src.skeleton, mapping=mapping,
                    quat_dtype=quat_dtype) as w:
        w.mark("stance_start", t[0])
        w.mark("stance_end", t[rest.n_frames - 1])
        w.mark("capture_start", t[rest.n_frames])
        w.mark("capture_end", t[-1])
        # Device clocks run off the capture clock (offset and ±40 ppm drift); bake must use the frame times.
        device_clock = 5.0 * np.arange(d) + t[:, None] * (1.0 + 40e-6 * np.linspace(-1, 1, d))
        for k in range(0, n, chunk):
            s = slice(k, k + chunk)
            w.append_frames(np.arange(n)[s], t[s] + 0.003, device_clock[s], q[s], missing[s], frame_time_s=t[s])
    return missing[rest.n_frames:]


@pytest.fixture(scope="module")
def clip(bvh_clips) -> tuple[Animation, Mapping]:
    anim = read_bvh(bvh_clips[0])
    mapping = suggest_mapping(anim.skeleton)
    return _source(anim, mapping), mapping


def test_bake_at_the_clip_rate_gives_the_clip_frame_for_frame(clip, tmp_path):
    src, mapping = clip
    offsets = quat.normalize(RNG.normal(size=(15, 4)))
    _simulate(tmp_path / "f.o2take", src, mapping, offsets, quat_dtype="float64")
    take = read_take(tmp_path / "f.o2take")
    result = bake(take, fps=src.rate_hz)
    anim = result.animation
    assert anim.n_frames == src.n_frames and anim.rate_hz == src.rate_hz
    assert np.allclose(result.times_s - take.marks["capture_start"], src.times_s(), atol=1e-9, rtol=0)
    assert quat.angle_between(anim.rotations, src.rotations).max() < 1e-6
    assert np.allclose(anim.translations[:, 1:], src.skeleton.offsets[1:])
    # root motion: the root travels by the posed frames' foot contacts from the stance (rest) root position
    track = root_trajectory(src.skeleton, src.rotations, src.rate_hz, *stance_pose(src.skeleton))
    assert np.allclose(anim.translations[:, 0], track.positions, atol=1e-6)
    assert np.ptp(track.positions[:, 2]) > 0.5 * src.skeleton.height()  # the walk travels
    assert result.contacts is not None and result.contacts.any(axis=1).mean() > 0.9  # a walk: a foot is down
    fixed = bake(take, fps=src.rate_hz, root_motion=False).animation
    assert np.allclose(fixed.translations, src.skeleton.offsets)  # off: the stance root position
    assert not result.held.any()
    # Through the int16 wire codec the error is the codec's resolution.
    _simulate(tmp_path / "w.o2take", src, mapping, offsets)
    wire = bake(read_take(tmp_path / "w.o2take"), fps=src.rate_hz).animation
    assert wire.n_frames == src.n_frames
    assert np.degrees(quat.angle_between(wire.rotations, src.rotations).max()) < 0.05


def test_chunked_posing_matches_and_stays_sign_continuous(clip, tmp_path, monkeypatch):
    src, mapping = clip
    _simulate(tmp_path / "k.o2take", src, mapping, quat.normalize(RNG.normal(size=(15, 4))), missing_rate=0.02)
    take = read_take(tmp_path / "k.o2take")
    whole = bake(take)
    monkeypatch.setattr(bake_module, "_CHUNK_FRAMES", 7)
    chunked = bake(take)
    assert np.array_equal(chunked.held, whole.held)
    assert quat.angle_between(chunked.animation.rotations, whole.animation.rotations).max() < 1e-12
    r = chunked.animation.rotations
    assert np.all(np.sum(r[1:] * r[:-1], axis=-1) >= 0)  # no sign flips at chunk joins, for the F-curves


def test_recalibration_from_a_chosen_stance_frame_and_heading(clip, tmp_path):
    """The subject stood in the clip's first pose (not the rest pose), facing 0.6 rad east of north."""
    src, mapping = clip
    offsets = quat.normalize(RNG.normal(size=(15, 4)))
    _simulate(tmp_path / "h.o2take", src, mapping, offsets, quat_dtype="float64", heading_rad=0.6, stance_frame=0)
    take = read_take(tmp_path / "h.o2take")
    good = bake(take, recalibrate=True, stance=stance_pose(src.skeleton, src, 0), heading_rad=0.6)
    # the trunk now bends from the frame-0 stance rather than from the rest pose
    assert quat.angle_between(good.animation.rotations, follow_the_rule(src, mapping, 0).rotations).max() < 1e-6
    assert np.allclose(good.animation.translations[:, 1:], src.translations[0, 1:])
    assert np.allclose(good.animation.translations[0, 0, [0, 2]], src.translations[0, 0, [0, 2]])  # starts there
    assert good.calibrations[0].spread_deg.max() < 1e-6
    rest_stance = bake(take, recalibrate=True, stance=stance_pose(src.skeleton), heading_rad=0.6)
    assert quat.angle_between(rest_stance.animation.rotations, src.rotations).max() > 0.1  # wrong stance model
    # A take that holds its calibration re-bakes with another mapping in the same stance and heading by default.
    with TakeWriter(tmp_path / "h2.o2take", take.device_ids, rate_hz=take.rate_hz, skeleton=src.skeleton,
                    quat_dtype="float64") as w:
        w.append_frames(take.frame_numbers, take.host_time_s, take.sample_time_s, take.quats_raw, take.missing,
                        take.frame_time_s)
        for name, t in take.marks.items():
            w.mark(name, t)
        w.add_calibration(good.calibrations[0])
    legs = Mapping({d: j for d, j in mapping.joints.items() if mapping.roles[d] in ("pelvis", "right_thigh",
                                                                                    "right_shin", "right_foot")})
    rebaked = bake(read_take(tmp_path / "h2.o2take"), mapping=legs)
    leg_joints = legs.joint_indices(src.skeleton)
    assert rebaked.calibrations[0].heading_rad == 0.6
    assert quat.angle_between(rebaked.animation.rotations[:, leg_joints], src.rotations[:, leg_joints]).max() < 1e-6


def test_resampling_held_samples_and_explicit_times(clip, tmp_path):
    src, mapping = clip
    offsets = quat.normalize(RNG.normal(size=(15, 4)))
    missing = _simulate(tmp_path / "m.o2take", src, mapping, offsets, quat_dtype="float64", missing_rate=0.05)
    take = read_take(tmp_path / "m.o2take")
    result = bake(take, fps=src.rate_hz)
    joints = mapping.joint_indices(src.skeleton)
    assert np.array_equal(result.held[:, joints], missing)
    assert result.held_fraction == pytest.approx(missing.mean())
    _, src_world = src.forward_kinematics()
    _, world = result.animation.forward_kinematics()
    for k, j in enumerate(joints):
        rows = np.flatnonzero(missing[:, k] & (np.arange(src.n_frames) > 0))
        for r in rows[:20]:
            last = r - 1
            while last > 0 and missing[last, k]:
                last -= 1
            assert quat.angle_between(world[r, j], src_world[last, j]) < 1e-6  # held at the last sample
    ok = ~result.held[:, joints]
    assert quat.angle_between(world[:, joints], src_world[:, joints])[ok].max() < 1e-6
    # 30 fps from 120 Hz: every fourth source frame, exactly where it was received (interpolated across gaps
    # when max_gap_s allows).
    at30 = bake(read_take(tmp_path / "m.o2take"), fps=30.0, max_gap_s=1.0)
    assert at30.animation.n_frames == (src.n_frames - 1) // 4 + 1 and at30.animation.rate_hz == 30.0
    assert not at30.held.any()
    received = ~missing[::4].any(axis=1)
    assert quat.angle_between(at30.animation.rotations, src.rotations[::4])[received].max() < 1e-6
    # Explicit output times half-way between samples: the root (pelvis device) is the slerp of its neighbours.
    start = take.marks["capture_start"]
    mid = bake(take, times_s=start + (np.arange(40) + 0.5) / src.rate_hz)
    assert mid.animation.n_frames == 40 and mid.animation.rate_hz == pytest.approx(src.rate_hz)
    both = ~missing[:40, 0] & ~missing[1:41, 0]
    halfway = quat.slerp(src.rotations[:40, 0], src.rotations[1:41, 0], 0.5)
    assert quat.angle_between(mid.animation.rotations[:, 0], halfway)[both].max() < 1e-6
    assert np.array_equal(mid.held[:, 0], ~both)  # a gap longer than 1.5 samples holds instead
    assert len(output_times(take, 24.0)) == int(np.floor(src.duration_s * 24 + 1e-6)) + 1


def test_piecewise_calibrations_and_rebake_with_another_mapping(tmp_path):
    sk = humanoid(UNREAL)
    mapping = suggest_mapping(sk)
    joints = mapping.joint_indices(sk)
    n = 240
    src = follow_the_rule(random_motion(sk, joints, n, 0.4, RNG), mapping)
    off1, off2 = quat.normalize(RNG.normal(size=(2, 15, 4)))
    # Devices re-strapped half-way (new offsets from frame 120 on), with a calibration for each mounting.
    q = np.concatenate([_device_quats(src, mapping, off1)[:120], _device_quats(src, mapping, off2)[120:]])
    rest_q = _device_quats(Animation.rest(sk), mapping, np.stack([off1, off2]))
    t = np.arange(n) / 60.0
    path = tmp_path / "p.o2take"
    with TakeWriter(path, mapping.device_ids, rate_hz=60.0, skeleton=sk, mapping=mapping,
                    quat_dtype="float64") as w:
        w.append_frames(np.arange(n), t, np.repeat(t[:, None], 15, 1), q)
        w.add_calibration(calibrate(sk, mapping, rest_q[:1]))
        w.add_calibration(calibrate(sk, mapping, rest_q[1:], valid_from_s=t[120]))
    result = bake(read_take(path))
    assert result.animation.n_frames == n and len(result.calibrations) == 2
    assert quat.angle_between(result.animation.rotations, src.rotations).max() < 1e-6
    # Without stance marks, re-calibrating is impossible and says so.
    with pytest.raises(MappingError, match="marks no stance window"):
        bake(read_take(path), recalibrate=True)
    # Re-bake a stance take with a smaller mapping (legs only): re-calibrated from the take's stance window.
    legs = Mapping({d: j for d, j in mapping.joints.items() if mapping.roles[d] in ("pelvis", "left_thigh",
                                                                                    "left_shin", "left_foot")})
    path2 = tmp_path / "s.o2take"
    _simulate(path2, src, mapping, off1, quat_dtype="float64")
    rebaked = bake(read_take(path2), mapping=legs).animation
    leg_joints = legs.joint_indices(sk)
    assert quat.angle_between(rebaked.rotations[:, leg_joints], src.rotations[:, leg_joints]).max() < 1e-6
    free = np.setdiff1d(np.arange(len(sk)), leg_joints)
    assert quat.angle_between(rebaked.rotations[:, free], quat.identity()).max() < 1e-9


def test_cli_bake_to_bvh_and_usd(clip, tmp_path, capsys):
    src, mapping = clip
    take_path = tmp_path / "c.o2take"
    _simulate(take_path, src, mapping, quat.normalize(RNG.normal(size=(15, 4))), quat_dtype="float64")
    out = tmp_path / "out.bvh"
    assert main(["bake", str(take_path), "--to", str(out), "--fps", "120"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"baked {src.n_frames} frames") and str(out) in line and "0.0 % held" in line
    back = read_bvh(out)
    assert back.n_frames == src.n_frames and back.skeleton.names == src.skeleton.names
    assert np.degrees(quat.angle_between(back.rotations, src.rotations).max()) < 1e-3
    usd = tmp_path / "out.usda"
    assert main(["bake", str(take_path), "--to", str(usd), "--fps", "30"]) == 0
    assert read_usd(usd).n_frames == (src.n_frames - 1) // 4 + 1
    assert main(["bake", str(take_path), "--to", str(tmp_path / "out.fbx")]) == 1
    assert "unsupported output type '.fbx'" in capsys.readouterr().err
    mapping_path = tmp_path / "legs.map.json"
    save_mapping(Mapping({1: "Nope"}), mapping_path)
    assert main(["bake", str(take_path), "--to", str(out), "--map", str(mapping_path), "--overwrite"]) == 1
    assert "unknown joint 'Nope'" in capsys.readouterr().err


def test_bake_speed_scales_to_an_hour_within_a_minute(tmp_path):
    """Five minutes of 15 devices at 64 Hz on a 21-joint body, baked to BVH at 60 fps: a twelfth of the 1-hour
    budget (60 s), with a 2x allowance for the shared test machine."""
    sk = humanoid(UNREAL)
    mapping = suggest_mapping(sk)
    n = 5 * 60 * 64
    t = np.arange(n) / 64.0
    q = quat.encode_int16(quat.from_rotvec(RNG.normal(scale=0.5, size=(n, 15, 3))))
    path = tmp_path / "long.o2take"
    with TakeWriter(path, mapping.device_ids, rate_hz=64.0, skeleton=sk, mapping=mapping) as w:
        for k in range(0, n, 640):
            w.append_frames(np.arange(k, k + 640), t[k:k + 640], np.repeat(t[k:k + 640, None], 15, 1), q[k:k + 640])
        w.add_calibration(calibrate(sk, mapping, quat.decode_int16(q[:64])))
    start, start_cpu = time.perf_counter(), time.process_time()
    result, _ = bake_file(path, tmp_path / "long.bvh", fps=60.0)
    elapsed, cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
    print(f"\nbaking 5 minutes: {elapsed:.2f} s wall, {cpu_s:.2f} s CPU, load {os.getloadavg()[0]:.1f}")
    assert result.animation.n_frames == int(np.floor(t[-1] * 60 + 1e-6)) + 1
    # the process's CPU time: what the bake costs, however loaded the machine (its wall time goes to the report)
    assert cpu_s < 2 * 60.0 / 12, f"baking 5 minutes took {cpu_s:.1f} s of CPU"
