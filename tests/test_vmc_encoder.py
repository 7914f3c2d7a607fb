"""VMC out's bundle encoder against python-osc and against forward kinematics: the bytes are exactly what
python-osc's OscBundleBuilder makes of the same values, and the values are each humanoid bone's pose relative to
its parent bone, made independently from the clip's world transforms (Unity axes, metres)."""

from __future__ import annotations

import numpy as np
import pytest
from pythonosc import osc_bundle_builder, osc_message_builder

from orient2_core.formats.bvh import read_bvh
from orient2_core.host import vmc
from orient2_core.host.plugins import PosedFrame
from orient2_core.model import frames, quat
from orient2_core.model.skeleton import Animation, Skeleton


def _frames(anim: Animation, mpu: float, step: int = 7) -> list[PosedFrame]:
    n = len(anim.skeleton)
    return [PosedFrame(k / anim.rate_hz, 0.0, anim.skeleton, anim.rotations[k], anim.translations[k, 0],
                       np.zeros(n, bool), mpu) for k in range(0, anim.n_frames, step)]


def _lifted(anim: Animation, rng: np.random.Generator) -> Animation:
    """The clip under two more joints above its root (a world that moves and turns, a lift that turns; the old root
    keeps its offset), so the Hips' chain is three joints long: the encoder's fold takes more than one step."""
    sk = anim.skeleton
    parents = np.concatenate([[-1, 0], np.where(sk.parents >= 0, sk.parents + 2, 1)])
    skeleton = Skeleton(names=["World", "Lift", *sk.names], parents=parents,
                        offsets=np.vstack([[0.0, 0.0, 0.0], [3.0, 12.0, -4.0], sk.offsets]))
    n = anim.n_frames
    rotations = np.concatenate([quat.normalize(rng.normal(size=(n, 2, 4))), anim.rotations], axis=1)
    translations = np.concatenate([rng.normal(size=(n, 1, 3)) * 10.0, np.broadcast_to([3.0, 12.0, -4.0], (n, 1, 3)),
                                   np.broadcast_to(sk.offsets, anim.translations.shape)], axis=1)
    return Animation(skeleton, rotations, translations, anim.rate_hz)


def _clips(paths: list) -> list[tuple[str, Animation]]:
    rng = np.random.default_rng(5)
    out = [(p.name, read_bvh(p)) for p in paths]
    return [*out, (f"{out[0][0]} lifted", _lifted(out[0][1], rng))]


def _python_osc_bundle(names: list[str], values: np.ndarray) -> bytes:
    """The bundle python-osc builds from ``values`` (T, then root and bones × 7), message by message."""
    f = osc_message_builder.OscMessageBuilder.ARG_TYPE_FLOAT
    builder = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
    ok = osc_message_builder.OscMessageBuilder("/VMC/Ext/OK")
    ok.add_arg(1)
    t = osc_message_builder.OscMessageBuilder("/VMC/Ext/T")
    t.add_arg(float(values[0]), f)
    messages = [ok, t]
    for k, name in enumerate(["root", *names]):
        m = osc_message_builder.OscMessageBuilder("/VMC/Ext/Root/Pos" if k == 0 else "/VMC/Ext/Bone/Pos")
        m.add_arg(name)
        for v in values[1 + 7 * k: 8 + 7 * k]:
            m.add_arg(float(v), f)
        messages.append(m)
    for m in messages:
        builder.add_content(m.build())
    return builder.build().dgram


def test_bundle_bytes_are_python_oscs_for_the_same_values(bvh_clips):
    for name, anim in _clips(bvh_clips):
        plan = vmc._SendPlan(anim.skeleton)
        for frame in _frames(anim, 0.0254, step=13):
            data = vmc.encode_frame(frame, plan)
            assert data == _python_osc_bundle(plan.names, plan.values(frame).copy()), name


def test_values_are_each_bones_pose_relative_to_its_parent_bone(bvh_clips):
    clips = _clips(bvh_clips)
    assert vmc._SendPlan(clips[-1][1].skeleton).chain.shape[1] == 3  # the lifted clip folds in two steps
    for _, anim in clips:
        sk = anim.skeleton
        bones = vmc.humanoid_bones(sk)
        plan = vmc._SendPlan(sk)
        mpu = 0.0254
        world_pos, world_rot = anim.forward_kinematics()
        rest_hips = sk.rest_positions()[bones["Hips"]]
        for frame, k in zip(_frames(anim, mpu), range(0, anim.n_frames, 7), strict=True):
            values = plan.values(frame).reshape(-1)[1:].reshape(-1, 7)
            hips = bones["Hips"]
            root_pos = frames.unity_from_yup_vectors((world_pos[k, hips] - rest_hips) * mpu)
            np.testing.assert_allclose(values[0], [*root_pos, 0, 0, 0, 1], atol=1e-9)
            for row, name in zip(values[1:], plan.names, strict=True):
                j = bones[name]
                parent = vmc.HUMANOID_PARENT[name]
                while parent is not None and parent not in bones:
                    parent = vmc.HUMANOID_PARENT[parent]
                if parent is None:
                    rot, pos = world_rot[k, j], rest_hips  # the root carries how far they moved
                else:
                    p = bones[parent]
                    rot = quat.multiply(quat.conjugate(world_rot[k, p]), world_rot[k, j])
                    pos = quat.rotate(quat.conjugate(world_rot[k, p]), world_pos[k, j] - world_pos[k, p])
                want_q = frames.unity_from_yup_quats(rot)
                np.testing.assert_allclose(row[:3], frames.unity_from_yup_vectors(pos * mpu), atol=1e-9)
                got_q = np.array([row[6], *row[3:6]])
                assert quat.angle_between(got_q, want_q) < 1e-9 and np.isclose(np.linalg.norm(got_q), 1.0)


def test_the_plan_reuses_its_buffer_but_every_bundle_is_its_own(bvh_clips):
    anim = read_bvh(bvh_clips[0])
    plan = vmc._SendPlan(anim.skeleton)
    a, b = _frames(anim, 0.05)[:2]
    first = vmc.encode_frame(a, plan)
    second = vmc.encode_frame(b, plan)
    assert first != second and first == vmc.encode_frame(a, vmc._SendPlan(anim.skeleton))


@pytest.mark.parametrize("bad", [np.nan, 0.0])
def test_a_degenerate_rotation_is_sent_as_the_identity_not_nan(bvh_clips, bad):
    anim = read_bvh(bvh_clips[0])
    frame = _frames(anim, 0.05)[0]
    q = np.array(frame.local_q)
    q[:] = bad  # nothing a rotation can be made of
    broken = PosedFrame(0.0, 0.0, anim.skeleton, q, frame.root_pos, frame.held, 0.05)
    values = vmc._SendPlan(anim.skeleton).values(broken).reshape(-1)[8:].reshape(-1, 7)
    assert np.all(np.isfinite(values[:, 3:])) and np.allclose(values[:, 3:], [0, 0, 0, 1])
