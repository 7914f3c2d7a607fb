"""The Poser's fast per-frame maths (one bilinear map of the device quaternions, plain-float trunk bending for one
frame) against the implementation it replaced, kept here as the reference: the same local rotations to 1e-12 and
the same flags, frame by frame and in batches, on real clips, every bend mode, with samples missing and devices
heard late."""

from __future__ import annotations

import types

import numpy as np
import pytest

from orient2_core.body.mapping import suggest_mapping
from orient2_core.body.stance import BEND_MODES, Poser, _share_per_axis, calibrate, stance_pose
from orient2_core.formats.bvh import read_bvh
from orient2_core.model import frames, quat


def _reference_power(q, t):
    """``q^t`` as the replaced implementation computed it."""
    w = np.abs(q[..., :1])
    v = q[..., 1:] * np.sign(q[..., :1] + (q[..., :1] == 0))
    n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    th = t[:, None] * np.arctan2(n, w)
    scale = np.sin(th) / np.maximum(n, 1e-300)
    scale = np.where(n > 1e-12, scale, t[:, None])
    out = np.empty_like(q)
    out[..., :1] = np.cos(th)
    out[..., 1:] = v * scale
    return out


def _reference_locals(self, q, missing, plan):
    """``Poser._locals`` as it was: world rotations through each device's 4×4 matrix, then each joint relative to
    its anchor, the stance between, and the bending chains' deviations raised to their shares."""
    basis = np.swapaxes(quat.multiply(quat.conjugate(np.eye(4))[..., None, :], np.eye(4)), -1, -2)
    index, sign = np.argmax(np.abs(basis), axis=0), np.sum(basis, axis=0)
    world = np.einsum("dab,...db->...da", self._to_segment, q)
    anchor = world[..., plan.anchors, :]
    relative = np.einsum("...jib,...jb->...ji", anchor[..., index] * sign, world[..., plan.devices, :])
    local = np.empty((*q.shape[:-2], *self._stance.shape))
    local[...] = self._stance
    local[..., plan.joints, :] = np.einsum("jab,...jb->...ja", plan.between, relative)
    if plan.bend_joints.size:
        dev = np.matmul(plan.bend_dev, relative[..., plan.bend_column, :, None])[..., 0]
        bent = (_reference_power(dev, plan.bend_weights) if plan.bend_axes is None
                else _share_per_axis(dev, plan))[..., None]  # the anatomical shares (per axis) are not replaced
        local[..., plan.bend_joints, :] = np.matmul(plan.bend_out, bent)[..., 0]
    flags = np.zeros(local.shape[:-1], bool)
    flags[..., plan.joints] = missing[..., plan.devices]
    flags[..., plan.unheard] = True
    return local, flags


def _pair(sk, cal, bend):
    fast = Poser(sk, cal, bend=bend)
    reference = Poser(sk, cal, bend=bend)
    reference._locals = types.MethodType(_reference_locals, reference)  # the replaced maths, on the same state
    return fast, reference


@pytest.mark.parametrize("bend", BEND_MODES)
def test_fast_posing_equals_the_replaced_implementation_on_real_clips(bvh_clips, bend):
    rng = np.random.default_rng(11)
    for clip in bvh_clips:
        src = read_bvh(clip)
        sk, mapping = src.skeleton, suggest_mapping(src.skeleton)
        joints = mapping.joint_indices(sk)
        n = min(src.n_frames, 240)
        # what the devices would report for the clip's motion (random mountings, a heading), plus noise
        _, world = src.forward_kinematics()
        offsets = quat.normalize(rng.normal(size=(len(joints), 4)))
        h = quat.from_axis_angle([0.0, 0.0, 1.0], 0.7)
        q = quat.multiply(quat.multiply(h, quat.multiply(frames.NED_FROM_YUP, world[:n, joints])), offsets)
        q = quat.normalize(q + rng.normal(scale=0.05, size=q.shape))
        q[rng.random(q.shape[:2]) < 0.5] *= -1.0  # either sign of a rotation arrives
        cal = calibrate(sk, mapping, q[:20], stance=stance_pose(sk, src, 5), heading_rad=0.7)
        missing = rng.random((n, len(joints))) < 0.1
        missing[:12, [0, 3]] = True  # two devices heard late
        missing[50:80, 7] = True
        q[missing] = np.nan
        fast, reference = _pair(sk, cal, bend)
        for i in range(n):
            got, held = fast.pose_frame(q[i], missing[i])
            want, want_held = reference.pose_frame(q[i], missing[i])
            assert np.abs(got - want).max() < 1e-12, (clip.name, i)
            assert np.array_equal(held, want_held)
        fast, reference = _pair(sk, cal, bend)
        for part in (slice(0, 7), slice(7, 100), slice(100, n)):  # batches, holding across calls
            got, held = fast.pose(q[part], missing[part])
            want, want_held = reference.pose(q[part], missing[part])
            assert np.abs(got - want).max() < 1e-12
            assert np.array_equal(held, want_held)
