"""Stay aligned (``body.align``): the knees' hinge constraint measures a shin's heading error against its thigh's
exactly, the filter removes the difference without touching other segments, finds nothing to correct in exact
data, runs the same frame by frame as over a batch, and ``bake(align=...)`` wires it in (off by default)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orient2_core.body.align import AlignParams, StayAligned
from orient2_core.body.bake import bake
from orient2_core.body.mapping import suggest_mapping
from orient2_core.body.stance import calibrate, stance_pose
from orient2_core.body.take import TakeWriter, read_take
from orient2_core.formats.bvh import read_bvh
from orient2_core.model import frames, quat
from orient2_core.sim.gait import locomotion

CLIP = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"
RATE_HZ = 60.0


@pytest.fixture(scope="module")
def walk():
    """A generated 40 s walk, its 15 devices' exact orientations (random mounts) and their calibration."""
    skeleton = read_bvh(CLIP).skeleton
    anim = locomotion(skeleton, "walk", seconds=40.0)
    mapping = suggest_mapping(skeleton)
    _, world = anim.forward_kinematics()
    rng = np.random.default_rng(5)
    mounts = quat.normalize(rng.normal(size=(len(mapping.device_ids), 4)))
    q = quat.multiply(quat.multiply(frames.NED_FROM_YUP, world[:, mapping.joint_indices(skeleton)]), mounts)
    cal = calibrate(skeleton, mapping, q[:10], stance=stance_pose(skeleton, anim, 0))
    roles = [mapping.roles[d] for d in mapping.device_ids]
    return skeleton, mapping, cal, q, roles


def _yawed(q, column, angle_rad):
    """``q`` with device ``column`` turned by ``angle_rad`` (per frame) about NED down: a heading error."""
    out = q.copy()
    out[:, column] = quat.multiply(quat.from_axis_angle([0.0, 0.0, 1.0], angle_rad)[:, None], q[:, column][:, None])[
        :, 0]
    return out


def _heading_deg(a, b):
    e = quat.multiply(a, quat.conjugate(b))
    e = e * np.where(e[..., :1] < 0, -1.0, 1.0)
    return np.degrees(2.0 * np.arctan2(e[..., 3], e[..., 0]))


def test_the_knee_measures_a_shin_heading_error_exactly(walk):
    skeleton, _mapping, cal, q, roles = walk
    aligner = StayAligned(skeleton, cal)
    assert aligner.active and len(aligner.edges) == 2  # the two knees
    shin = roles.index("left_shin")
    error = np.radians(12.0) * np.ones(q.shape[0])
    delta, info = aligner._measure(_yawed(q, shin, error))
    edge = next(e for e, (_pa, c, *_r) in enumerate(aligner.edges) if c == shin)
    upright = info[:, edge] > 0.5 * info[:, edge].max()
    assert upright.mean() > 0.9  # walking, the shin is near vertical most of the time: the error shows
    np.testing.assert_allclose(np.degrees(delta[upright, edge]), 12.0, atol=0.5)
    clean, _ = aligner._measure(q)
    assert np.abs(np.degrees(clean[upright])).max() < 0.5  # exact data: the knee is a hinge


def test_a_drifting_shin_is_pulled_to_its_thigh_and_nothing_else_moves(walk):
    skeleton, _mapping, cal, q, roles = walk
    shin, thigh = roles.index("right_shin"), roles.index("right_thigh")
    t = np.arange(q.shape[0]) / RATE_HZ
    ramp = np.radians(15.0) * np.clip((t - 5.0) / 20.0, 0.0, 1.0)  # 15° over 20 s, a steel object's pull
    bad = _yawed(q, shin, ramp)
    fixed, x = StayAligned(skeleton, cal).correct(bad, RATE_HZ)
    before = _heading_deg(bad[:, shin], q[:, shin]) - _heading_deg(bad[:, thigh], q[:, thigh])
    after = _heading_deg(fixed[:, shin], q[:, shin]) - _heading_deg(fixed[:, thigh], q[:, thigh])
    late = t > 28.0
    assert np.abs(before[late]).min() > 14.0
    assert np.abs(after[late]).max() < 3.0  # the knee is straight again (its axis learnt while the error grew)
    # the error is shared by the uncertainties of the two (equal): each carries about half, nothing else moves
    assert np.abs(_heading_deg(fixed[late, shin], q[late, shin])).max() < 10.0
    others = [k for k in range(len(roles)) if k not in (shin, thigh, roles.index("left_shin"),
                                                        roles.index("left_thigh"))]
    assert np.all(x[:, others] == 0.0)
    np.testing.assert_array_equal(fixed[:, others], quat.normalize(bad[:, others]))


def test_exact_data_is_left_alone_and_streaming_matches_the_batch(walk):
    skeleton, _mapping, cal, q, _roles = walk
    _, x = StayAligned(skeleton, cal).correct(q, RATE_HZ)
    assert np.degrees(np.abs(x)).max() < 0.3
    n = 600
    live = StayAligned(skeleton, cal)
    stepped = np.array([live.step(q[k], RATE_HZ) for k in range(n)])
    batch, _ = StayAligned(skeleton, cal).correct(q[:n], RATE_HZ)
    assert np.degrees(quat.angle_between(stepped, batch)).max() < 1e-6
    # no knees mapped: nothing to do
    from orient2_core.body.mapping import Mapping

    arms = Mapping({d: j for d, j in cal.mapping.joints.items() if "Arm" in j or "Hand" in j},
                   {d: r for d, r in cal.mapping.roles.items() if "arm" in r or "hand" in r})
    idx = [cal.device_ids.index(d) for d in arms.device_ids]
    cal_arms = calibrate(skeleton, arms, q[:10, idx], stance=(cal.stance_rotations, cal.stance_translations))
    none = StayAligned(skeleton, cal_arms)
    assert not none.active
    np.testing.assert_array_equal(none.correct(q[:50, idx], RATE_HZ)[1], 0.0)


def test_bake_runs_it_when_asked(walk, tmp_path):
    skeleton, mapping, cal, q, roles = walk
    n = 900
    shin = roles.index("left_shin")
    bad = _yawed(q[:n], shin, np.radians(10.0) * np.clip(np.arange(n) / RATE_HZ / 10.0, 0.0, 1.0))
    path = tmp_path / "a.o2take"
    with TakeWriter(path, mapping.device_ids, rate_hz=RATE_HZ, skeleton=skeleton, mapping=mapping,
                    quat_dtype="float64") as w:
        t = np.arange(n) / RATE_HZ
        w.append_frames(np.arange(n), t, np.repeat(t[:, None], len(roles), 1), bad, frame_time_s=t)
        w.add_calibration(cal)
    take = read_take(path)
    plain = bake(take, root_motion=False)
    assert plain.heading_corrections is None
    aligned = bake(take, root_motion=False, align=AlignParams())
    assert aligned.heading_corrections.shape == (n, len(roles))
    assert np.degrees(np.abs(aligned.heading_corrections[-1, shin])) > 3.0
    j = skeleton.index(mapping.joints[mapping.device_ids[shin]])
    knee_twist = quat.angle_between(plain.animation.rotations[-1, j], aligned.animation.rotations[-1, j])
    assert np.degrees(knee_twist) > 3.0  # the posed knee changed where the correction acted
    # the command line's switch: the same bake
    from orient2_core.cli import main

    for flag, name in (([], "plain.bvh"), (["--align"], "aligned.bvh")):
        assert main(["bake", str(path), "--to", str(tmp_path / name), "--no-root-motion", *flag]) == 0
    for name, ref in (("plain.bvh", plain), ("aligned.bvh", aligned)):
        back = read_bvh(tmp_path / name)
        assert np.degrees(quat.angle_between(back.rotations[-1, j], ref.animation.rotations[-1, j])) < 0.01
