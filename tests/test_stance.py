"""Stance calibration and posing: synthetic device orientations made from a known animation (FK world rotations of
the mapped segments in NED, times random sensor-to-segment offsets) come back as the source joint rotations."""

from __future__ import annotations

import json

import numpy as np
import pytest
from humanoids import MIXAMO, follow_the_rule, humanoid, random_motion

from orient2_core.body.mapping import Mapping, suggest_mapping
from orient2_core.body.stance import (
    Calibration,
    Poser,
    calibrate,
    estimate_heading,
    hold_missing,
    pose,
    stance_pose,
)
from orient2_core.errors import MappingError
from orient2_core.formats.bvh import read_bvh
from orient2_core.model import frames, quat
from orient2_core.model.skeleton import Animation

RNG = np.random.default_rng(7)


def _devices(anim: Animation, joints: np.ndarray, offsets: np.ndarray, heading_rad: float) -> np.ndarray:
    """What the devices would report: Q = H(ψ) ⊗ NED_FROM_YUP ⊗ W_segment ⊗ O."""
    _, world = anim.forward_kinematics()
    h = quat.from_axis_angle([0.0, 0.0, 1.0], heading_rad)
    return quat.multiply(quat.multiply(h, quat.multiply(frames.NED_FROM_YUP, world[:, joints])), offsets)


def _frozen_unmapped(anim: Animation, joints: np.ndarray, frame: int = 0) -> Animation:
    """The source with unmapped joints held at their stance rotation (the posing rule), so all joints compare."""
    rot = anim.rotations.copy()
    free = np.setdiff1d(np.arange(len(anim.skeleton)), joints)
    rot[:, free] = rot[frame, free]
    return Animation(anim.skeleton, rot, anim.translations, anim.rate_hz)


def test_round_trip_on_a_clip(bvh_clips):
    src = read_bvh(bvh_clips[0])
    mapping = suggest_mapping(src.skeleton)
    joints = mapping.joint_indices(src.skeleton)
    src = follow_the_rule(src, mapping, frame=0)
    offsets = quat.normalize(RNG.normal(size=(len(joints), 4)))
    heading = 0.9
    q = _devices(src, joints, offsets, heading)
    cal = calibrate(src.skeleton, mapping, np.repeat(q[:1], 30, axis=0), stance=stance_pose(src.skeleton, src, 0),
                    heading_rad=heading)
    assert np.all(quat.angle_between(cal.sensor_to_segment, offsets) < 1e-9)
    assert np.all(cal.spread_deg < 1e-6)
    rotations, held = pose(src.skeleton, cal, q)
    err = quat.angle_between(rotations, src.rotations)
    assert err[:, joints].max() < 1e-6
    assert err.max() < 1e-6  # unmapped joints follow the rule: limbs' hold their stance, the trunk bends
    assert not held.any()
    # The heading matters: assuming the subject faced north when it faced 0.9 rad east of it bends the joints.
    wrong = calibrate(src.skeleton, mapping, q[:1], stance=stance_pose(src.skeleton, src, 0), heading_rad=0.0)
    assert quat.angle_between(pose(src.skeleton, wrong, q)[0], src.rotations)[:, joints].max() > 0.05


def test_round_trip_on_a_42_joint_skeleton_from_the_rest_pose():
    sk = humanoid(MIXAMO, big=True)
    mapping = suggest_mapping(sk)
    joints = mapping.joint_indices(sk)
    n = 200
    src = follow_the_rule(random_motion(sk, joints, n, 0.6, RNG), mapping)
    offsets = quat.normalize(RNG.normal(size=(len(joints), 4)))
    stance = _devices(Animation.rest(sk), joints, offsets, -2.0)
    cal = calibrate(sk, mapping, stance, heading_rad=-2.0)
    rotations, _ = pose(sk, cal, _devices(src, joints, offsets, -2.0))
    assert quat.angle_between(rotations, src.rotations).max() < 1e-6


def test_quality_figures_and_recalibration():
    sk = humanoid(MIXAMO)
    mapping = suggest_mapping(sk)
    joints = mapping.joint_indices(sk)
    offsets = quat.normalize(RNG.normal(size=(len(joints), 4)))
    still = _devices(Animation.rest(sk), joints, offsets, 0.0)
    # 2° RMS jitter on every device during the window.
    jitter = quat.from_rotvec(RNG.normal(scale=np.radians(2.0) / np.sqrt(3), size=(2000, len(joints), 3)))
    cal = calibrate(sk, mapping, quat.multiply(still, jitter))
    assert np.allclose(cal.spread_deg, 2.0, atol=0.15)
    assert np.all(np.isnan(cal.stance_error_deg))  # no reference mounting, so no judgement of the stance
    assert np.all(quat.angle_between(cal.sensor_to_segment, offsets) < np.radians(0.2))
    # Re-calibrating with the left forearm tilted 15° away from the stance: judged through the first offsets.
    k = list(mapping.device_ids).index(next(d for d, r in mapping.roles.items() if r == "left_forearm"))
    rest = Animation.rest(sk)
    rest.rotations[0, joints[k]] = quat.from_axis_angle([0.0, 0.0, 1.0], np.radians(15.0))
    again = calibrate(sk, mapping, _devices(rest, joints, offsets, 0.0), reference=cal, valid_from_s=12.5)
    assert again.stance_error_deg[k] == pytest.approx(15.0, abs=0.3)
    assert again.stance_error_deg[k + 1] == pytest.approx(15.0, abs=0.3)  # the hand rides on the forearm
    others = np.delete(again.stance_error_deg, [k, k + 1])
    assert others.max() < 0.3 and again.valid_from_s == 12.5
    back = Calibration.from_dict(json.loads(json.dumps(again.to_dict())))
    assert np.array_equal(back.sensor_to_segment, again.sensor_to_segment)
    assert back.mapping.joints == mapping.joints and back.valid_from_s == 12.5
    assert np.array_equal(back.stance_error_deg, again.stance_error_deg)
    assert np.all(np.isnan(Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))).stance_error_deg))


def test_missing_data_holds_the_last_value_and_is_flagged():
    sk = humanoid(MIXAMO)
    mapping = suggest_mapping(sk)
    joints = mapping.joint_indices(sk)
    n = 50
    src = random_motion(sk, joints, n, 0.5, RNG)
    offsets = quat.normalize(RNG.normal(size=(len(joints), 4)))
    q = _devices(src, joints, offsets, 0.0)
    cal = calibrate(sk, mapping, _devices(Animation.rest(sk), joints, offsets, 0.0))
    missing = np.zeros((n, len(joints)), bool)
    missing[10:20, 4] = True  # left forearm drops out for ten frames
    missing[:5, 0] = True  # the pelvis starts late
    missing[:, 14] = True  # the right foot is never heard
    q[missing] = np.nan  # whatever a missing slot holds must not matter
    rotations, held = pose(sk, cal, q, missing)
    fa, pelvis, foot = joints[4], joints[0], joints[14]
    world = _world_rotations(sk, rotations)
    _, src_world = src.forward_kinematics()
    assert quat.angle_between(world[10:20, fa], src_world[9, fa]).max() < 1e-9  # held at frame 9
    assert quat.angle_between(world[:5, pelvis], src_world[5, pelvis]).max() < 1e-9  # first valid sample
    assert quat.angle_between(rotations[:, foot], quat.identity()).max() < 1e-9  # follows the shin, as unmapped
    assert np.array_equal(held[:, fa], missing[:, 4]) and held[:, foot].all() and held[:5, pelvis].all()
    ok = ~held[:, joints]
    assert quat.angle_between(world[:, joints], src_world[:, joints])[ok].max() < 1e-6
    assert np.isfinite(rotations).all()


def _world_rotations(sk, rotations):
    anim = Animation(sk, rotations, np.broadcast_to(sk.offsets, (*rotations.shape[:2], 3)), 60.0)
    return anim.forward_kinematics()[1]


def test_hold_missing_and_quat_mean():
    q = quat.normalize(RNG.normal(size=(6, 2, 4)))
    miss = np.array([[1, 0], [0, 0], [1, 1], [1, 0], [0, 0], [1, 1]], bool)
    filled, heard = hold_missing(q, miss)
    assert heard.all()
    assert np.array_equal(filled[:, 0], q[[1, 1, 1, 1, 4, 4], 0])
    assert np.array_equal(filled[:, 1], q[[0, 1, 1, 3, 4, 4], 1])
    base = quat.from_rotvec([0.3, -0.2, 0.1])
    spread = quat.multiply(base, quat.from_rotvec(np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.05, 0], [0, -0.05, 0]])))
    spread[1] *= -1  # sign must not matter
    assert quat.angle_between(quat.mean(spread), base) < 1e-3


def test_calibration_input_errors():
    sk = humanoid(MIXAMO)
    mapping = suggest_mapping(sk)
    with pytest.raises(MappingError, match=r"shape \(samples, 15, 4\)"):
        calibrate(sk, mapping, np.zeros((10, 14, 4)))
    q = quat.identity((10, 15))
    miss = np.zeros((10, 15), bool)
    miss[:, 3] = True
    with pytest.raises(MappingError, match=r"device\(s\) \[4\] sent no sample"):
        calibrate(sk, mapping, q, missing=miss)
    with pytest.raises(MappingError, match="another skeleton"):
        pose(humanoid(MIXAMO, big=True), calibrate(sk, mapping, q), q)


def test_heading_from_t_pose_then_n_pose():
    """The arms' swing from T- to N-pose gives the subject's heading whatever the mounting offsets."""
    sk = humanoid(MIXAMO)
    mapping = suggest_mapping(sk)
    joints = mapping.joint_indices(sk)
    offsets = quat.normalize(RNG.normal(size=(len(joints), 4)))
    n_pose = Animation.rest(sk)
    for name, sign in (("mixamorig:LeftArm", -1.0), ("mixamorig:RightArm", 1.0)):
        n_pose.rotations[0, sk.index(name)] = quat.from_axis_angle([0.0, 0.0, 1.0], sign * np.pi / 2)
    for heading in (0.0, 0.9, -2.5, 3.0):
        q_t = _devices(Animation.rest(sk), joints, offsets, heading)[0]
        q_n = _devices(n_pose, joints, offsets, heading)[0]
        psi, residual = estimate_heading(sk, mapping, q_t, q_n, None, stance_pose(sk, n_pose, 0))
        assert np.isclose(np.angle(np.exp(1j * (psi - heading))), 0.0, atol=1e-9) and residual < 1e-6
        # With 1° RMS jitter in both windows (averaged over 100 samples), still well under a degree.
        jitter = quat.from_rotvec(RNG.normal(scale=np.radians(1.0) / np.sqrt(3), size=(2, 100, len(joints), 3)))
        noisy = [quat.mean(quat.multiply(q, j)) for q, j in zip((q_t, q_n), jitter, strict=True)]
        psi, residual = estimate_heading(sk, mapping, *noisy, None, stance_pose(sk, n_pose, 0))
        assert abs(np.degrees(np.angle(np.exp(1j * (psi - heading))))) < 0.5 and residual < 1.0
    q_t = _devices(Animation.rest(sk), joints, offsets, 0.0)[0]
    with pytest.raises(MappingError, match="cannot give the heading"):
        estimate_heading(sk, mapping, q_t, q_t, None, stance_pose(sk))


def _reference_pose(sk, cal, q):
    """The posing rule written joint by joint (module docstring), for one frame of complete unit quaternions."""
    joints = list(cal.mapping.joint_indices(sk))
    left = quat.conjugate(quat.multiply(quat.from_axis_angle([0.0, 0.0, 1.0], cal.heading_rad), frames.NED_FROM_YUP))
    world, local = quat.identity((len(sk),)), cal.stance_rotations.copy()
    for j, p in enumerate(sk.parents):
        parent = world[p] if p >= 0 else quat.identity()
        if j in joints:
            k = joints.index(j)
            world[j] = quat.multiply(quat.multiply(left, q[k]), quat.conjugate(cal.sensor_to_segment[k]))
            local[j] = quat.multiply(quat.conjugate(parent), world[j])
        else:
            world[j] = quat.multiply(parent, local[j])
    # the trunk's untracked joints between two tracked ones then share the bend (humanoids.follow_the_rule)
    one = Animation(sk, local[None], np.broadcast_to(sk.offsets, (1, len(sk), 3)), 60.0)
    return follow_the_rule(one, cal.mapping, stance=cal.stance_rotations).rotations[0]


def _stance_calibration(src, mapping, rng):
    """A calibration on the clip's frame 10 (non-identity stance locals on the unmapped joints in between)."""
    q = quat.normalize(rng.normal(size=(3, len(mapping.device_ids), 4)))
    return calibrate(src.skeleton, mapping, q, stance=stance_pose(src.skeleton, src, 10), heading_rad=0.4)


def test_single_frame_path_equals_the_batch_and_the_rule(bvh_clips):
    src = read_bvh(bvh_clips[0])
    sk, mapping = src.skeleton, suggest_mapping(src.skeleton)
    cal = _stance_calibration(src, mapping, RNG)
    n = 120
    q = quat.normalize(RNG.normal(size=(n, 15, 4)))
    missing = RNG.random((n, 15)) < 0.2
    missing[0] = False  # every device heard in the first frame: the streaming hold and the batch agree from there
    missing[30:60, 7] = True
    q[missing] = np.nan
    batch, batch_held = pose(sk, cal, q, missing)
    poser = Poser(sk, cal)
    stream = [poser.pose_frame(q[i], missing[i]) for i in range(n)]
    assert np.array_equal(np.array([h for _, h in stream]), batch_held)
    assert quat.angle_between(np.array([r for r, _ in stream]), batch).max() < 1e-9
    filled, _ = hold_missing(q, missing)
    for i in (0, 45, n - 1):
        assert quat.angle_between(stream[i][0], _reference_pose(sk, cal, filled[i])).max() < 1e-9
    # A Poser keeps holding across batch calls: two halves pose like the whole.
    halves = Poser(sk, cal)
    first, second = halves.pose(q[:45], missing[:45]), halves.pose(q[45:], missing[45:])
    assert quat.angle_between(np.concatenate([first[0], second[0]]), batch).max() < 1e-9
    assert np.array_equal(np.concatenate([first[1], second[1]]), batch_held)


def test_single_frame_path_before_a_device_is_heard(bvh_clips):
    src = read_bvh(bvh_clips[0])
    sk, mapping = src.skeleton, suggest_mapping(src.skeleton)
    cal = _stance_calibration(src, mapping, RNG)
    joints = mapping.joint_indices(sk)
    poser = Poser(sk, cal)
    q = quat.normalize(RNG.normal(size=(2, 15, 4)))
    late = np.zeros(15, bool)
    late[[0, 4]] = True  # the pelvis and the left forearm are not heard yet
    rot, held = poser.pose_frame(q[0], late)
    assert set(np.flatnonzero(held)) == {joints[0], joints[4]}
    # Not heard yet: exactly as if those devices were not mapped (their joints keep the stance rotation).
    keep = np.flatnonzero(~late)
    fewer = Mapping({d: j for d, j in mapping.joints.items() if d in np.array(mapping.device_ids)[keep]})
    unmapped = Calibration(fewer, cal.joint_names, cal.sensor_to_segment[keep], cal.heading_rad,
                           cal.stance_rotations, cal.stance_translations, cal.spread_deg[keep],
                           cal.stance_error_deg[keep])
    assert quat.angle_between(rot, _reference_pose(sk, unmapped, q[0, keep])).max() < 1e-9
    # Once heard, everything poses; a device missing later holds its last sample.
    rot, held = poser.pose_frame(q[1])
    assert not held.any() and quat.angle_between(rot, _reference_pose(sk, cal, q[1])).max() < 1e-9
    rot2, held = poser.pose_frame(np.full((15, 4), np.nan), np.ones(15, bool))  # every device drops out
    assert held[joints].all() and quat.angle_between(rot2, rot).max() < 1e-9
    with pytest.raises(MappingError, match=r"shape \(15, 4\)"):
        poser.pose_frame(q)


def test_a_partial_layout_poses_by_the_rule(bvh_clips):
    """Seven devices (trunk, head, thighs, shins): the rest of the body follows with its stance rotations, but for
    the untracked spine and neck joints between pelvis, chest and head, which bend."""
    src = read_bvh(bvh_clips[0])
    sk = src.skeleton
    mapping = suggest_mapping(sk, range(1, 8))
    cal = _stance_calibration(src, mapping, RNG)
    q = quat.normalize(RNG.normal(size=(5, 7, 4)))
    rot, held = pose(sk, cal, q)
    assert not held.any()
    for i in range(5):
        assert quat.angle_between(rot[i], _reference_pose(sk, cal, q[i])).max() < 1e-9
    free = np.setdiff1d(np.arange(len(sk)), mapping.joint_indices(sk))
    trunk = np.array([sk.index(n) for n in ("LowerBack", "Spine", "Neck", "Neck1")])
    limbs = np.setdiff1d(free, trunk)
    assert quat.angle_between(rot[:, limbs], cal.stance_rotations[limbs]).max() < 1e-12
    assert quat.angle_between(rot[:, trunk], cal.stance_rotations[trunk]).min() > 1e-3  # the trunk bends
    stiff, _ = pose(sk, cal, q, bend="stiff")
    assert quat.angle_between(stiff[:, free], cal.stance_rotations[free]).max() < 1e-12


def test_the_trunk_bends_between_tracked_pelvis_and_chest(bvh_clips):
    """A chest device pitched 30° forward from the rest stance: the untracked lower back and spine share the bend by
    bone length (the bones' middles along the chain), the neck's joints hold, so the chest ends up where a bent
    spine puts it rather than pivoting at the chest joint."""
    src = read_bvh(bvh_clips[0])
    sk, mapping = src.skeleton, suggest_mapping(src.skeleton)
    joints = mapping.joint_indices(sk)
    rest = Animation.rest(sk)
    cal = calibrate(sk, mapping, _devices(rest, joints, quat.identity((15,)), 0.0)[:1])
    bent = rest.rotations.copy()
    chest = sk.index(mapping.joints[next(d for d, r in mapping.roles.items() if r == "chest")])
    bent[0, chest] = quat.from_axis_angle([1.0, 0.0, 0.0], np.radians(30.0))
    q = _devices(Animation(sk, bent, rest.translations, 60.0), joints, quat.identity((15,)), 0.0)
    by_length, _ = pose(sk, cal, q)
    lb, sp = sk.index("LowerBack"), sk.index("Spine")
    s = np.cumsum([0.0, *(np.linalg.norm(sk.offsets[j]) for j in (lb, sp, chest))])
    shares = np.diff([0.0, (s[1] + s[2]) / (2 * s[3]), (s[2] + s[3]) / (2 * s[3]), 1.0])
    angles = np.degrees(quat.angle_between(by_length[0, [lb, sp, chest]], quat.identity()))
    np.testing.assert_allclose(angles, 30.0 * shares, atol=1e-9)
    uniform, _ = pose(sk, cal, q, bend="uniform")
    np.testing.assert_allclose(np.degrees(quat.angle_between(uniform[0, [lb, sp, chest]], quat.identity())), 10.0,
                               atol=1e-9)
    _, world = Animation(sk, by_length, rest.translations, 60.0).forward_kinematics()
    assert quat.angle_between(world[0, chest], quat.multiply(world[0, 0], bent[0, chest])) < 1e-9  # chest exact
    with pytest.raises(MappingError, match="trunk bend"):
        Poser(sk, cal, bend="curly")


def test_the_anatomical_bend_shares_each_axis_by_the_spines_range_of_motion(bvh_clips):
    """bend="anatomical": a chest device turned about one body axis from the rest stance; the untracked lower back
    and spine turn about that same axis, the chest lands exactly on its device, and the shares follow the spine's
    ranges of motion (White & Panjabi): axial twist is mostly thoracic (the lower back takes less of it than by
    length), flexion mostly lumbar (the lower back takes more of flexion than of twist)."""
    src = read_bvh(bvh_clips[0])
    sk, mapping = src.skeleton, suggest_mapping(src.skeleton)
    joints = mapping.joint_indices(sk)
    rest = Animation.rest(sk)
    cal = calibrate(sk, mapping, _devices(rest, joints, quat.identity((15,)), 0.0)[:1])
    chest = sk.index(mapping.joints[next(d for d, r in mapping.roles.items() if r == "chest")])
    lb, sp = sk.index("LowerBack"), sk.index("Spine")
    share = {}
    r = sk.rest_positions()
    up = (r[chest] - r[0]) / np.linalg.norm(r[chest] - r[0])  # the twist axis: the spine's own rest direction
    left = np.array([1.0, 0.0, 0.0]) - up[0] * up
    left /= np.linalg.norm(left)
    for name, axis in (("flexion", left), ("lateral", np.cross(up, left)), ("twist", up)):
        bent = rest.rotations.copy()
        bent[0, chest] = quat.from_axis_angle(axis, np.radians(30.0))
        q = _devices(Animation(sk, bent, rest.translations, 60.0), joints, quat.identity((15,)), 0.0)
        rot, _ = pose(sk, cal, q, bend="anatomical")
        _, world = Animation(sk, rot, rest.translations, 60.0).forward_kinematics()
        assert quat.angle_between(world[0, chest], quat.multiply(world[0, 0], bent[0, chest])) < 1e-9  # exact
        rv = quat.to_rotvec(rot[0, [lb, sp, chest]])
        np.testing.assert_allclose(np.cross(rv, axis), 0.0, atol=1e-9)  # each bone about the same body axis
        angles = np.degrees(rv @ np.asarray(axis))
        assert np.all(angles > -1e-9) and abs(angles.sum() - 30.0) < 1e-9  # shares add up to the whole
        share[name] = angles / 30.0
    by_length, _ = pose(sk, cal, q, bend="length")
    length_lb = np.degrees(quat.angle_between(by_length[0, lb], quat.identity())) / 30.0
    assert share["twist"][0] < 0.6 * length_lb and share["twist"][0] < share["flexion"][0]
    assert share["lateral"][0] < share["flexion"][0]


def test_heading_and_strap_yaws_from_a_second_pose_in_a_simulated_take(bvh_clips, tmp_path):
    """The subject faces 115° west of north, its 15 straps sit at random mounting rotations (any yaw, well past
    ±90°); after the stance it lowers its arms for 2 s (second_stance): the take's heading calibration finds the
    bearing, so the strap offsets come out right and the baked body matches the clip; bad pose pairs are refused."""
    from orient2_core.body.bake import bake, heading_calibration
    from orient2_core.body.stance import second_stance
    from orient2_core.body.take import read_take
    from orient2_core.sim.simulation import simulate_take

    clip = read_bvh(bvh_clips[0])
    psi = -2.0
    cap = simulate_take(clip, tmp_path / "h.o2take", heading_s=2.0, subject_heading_rad=psi, seed=3)
    assert abs(cap.heading.heading_rad - psi) < np.radians(1.0)
    assert cap.heading.extra["heading_residual_deg"] < 2.0 and max(cap.heading.extra["second_spread_deg"]) < 3.0
    take = read_take(tmp_path / "h.o2take")
    assert take.calibrations[-1].heading_rad == pytest.approx(cap.heading.heading_rad)
    _, w_src = clip.forward_kinematics()
    joints = cap.mapping.joint_indices(clip.skeleton)

    def error(anim: Animation) -> float:
        _, w = anim.forward_kinematics()
        return float(np.degrees(quat.angle_between(w[:, joints], w_src[:, joints])).mean())

    assert error(bake(take, fps=clip.rate_hz).animation) < 3.0  # the heading calibration is the one bake uses
    assert error(bake(take, fps=clip.rate_hz, calibration=take.calibrations[0]).animation) > 30.0  # north assumed
    stance = stance_pose(clip.skeleton, clip, 0)
    with pytest.raises(MappingError, match="residual"):  # the subject lowered its arms less than modelled
        heading_calibration(take, clip.skeleton, cap.mapping, stance, second_stance(clip.skeleton, stance, 25.0))
    take.marks["heading_start"], take.marks["heading_end"] = take.marks["stance_start"], take.marks["stance_end"]
    with pytest.raises(MappingError, match="do not differ"):  # the same pose twice: no heading in it
        heading_calibration(take, clip.skeleton, cap.mapping, stance, stance)
    del take.marks["heading_end"]
    with pytest.raises(MappingError, match="heading_end"):
        heading_calibration(take, clip.skeleton, cap.mapping, stance, second_stance(clip.skeleton, stance))
