"""Acceptance matrix on real bpy: six characters made the way artists get them, each driven live and baked from
the actor's bake of one simulated take through :class:`blender_addon.character.Character`; every limb's
direction relative to the body (a frame from joint positions read back from Blender, so rolls, rests, units and
object transforms do not matter) matches the actor's: mean ≤ 2°, p95 ≤ 5°.

Characters: a BVH imported by Blender's BVH importer (HumanIK names, cm); Mixamo names through Blender's FBX
exporter and importer (armature rotated X +90°, scale 0.01, Y-up cm data); a Rigify rig generated from the human
metarig; UE5 mannequin names in an A-pose, turned to face +Y; VRM humanoid (``J_Bip_*``) in an A-pose; 3ds Max
Biped names (clavicles on the neck) under a rotated, scaled parent."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import bpy
import numpy as np
import pytest
from humanoids import BIPED, HUMANIK, MIXAMO, UNREAL, humanoid
from mathutils import Matrix
from test_retarget import _a_pose

from blender_addon import armature, character
from orient2_core.body.bake import bake
from orient2_core.body.retarget import direction_errors_deg, limb_directions
from orient2_core.body.take import read_take
from orient2_core.formats.bvh import read_bvh
from orient2_core.formats.exporters import write_animation
from orient2_core.model import frames, quat
from orient2_core.model.skeleton import Animation, Skeleton

VRM = {"root": "Root", "hips": "J_Bip_C_Hips", "spine": "J_Bip_C_Spine", "spine1": "J_Bip_C_Chest",
       "chest": "J_Bip_C_UpperChest", "neck": "J_Bip_C_Neck", "head": "J_Bip_C_Head", "headtop": "J_Adj_C_HeadTop",
       "clavicle": "J_Bip_{s}_Shoulder", "upperarm": "J_Bip_{s}_UpperArm", "upperarm_twist": "J_Sec_{s}_UpperArmTwist",
       "forearm": "J_Bip_{s}_LowerArm", "forearm_twist": "J_Sec_{s}_LowerArmTwist", "hand": "J_Bip_{s}_Hand",
       "thigh": "J_Bip_{s}_UpperLeg", "shin": "J_Bip_{s}_LowerLeg", "foot": "J_Bip_{s}_Foot",
       "toe": "J_Bip_{s}_ToeBase", "toe_end": "J_Bip_{s}_ToeEnd", "finger": "J_Bip_{s}_Index{k}",
       "thumb2": "J_Bip_{s}_Thumb2", "side": {"L": "L", "R": "R"}}
SECONDS = 2.0
LIVE_EVERY = 1  # live: every frame posed in turn, the rig evaluated in between (as the timer and the redraws do)


@pytest.fixture(scope="module")
def actor(tmp_path_factory, bvh_clips):
    """The actor's bake of one simulated take (devices → emulator → host → journal → bake)."""
    from orient2_core.sim.simulation import simulate_take

    clip = read_bvh(bvh_clips[0])
    clip = clip.select_frames(slice(0, int(SECONDS * clip.rate_hz)))
    path = tmp_path_factory.mktemp("take") / "actor.o2take"
    simulate_take(clip, path, stance_s=1.0, overwrite=True)
    result = bake(read_take(path), fps=30.0)
    return result.animation, result.calibrations[0].stance_rotations


def _fresh() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _bvh_import(tmp_path) -> bpy.types.Object:
    write_animation(Animation.rest(humanoid(HUMANIK, big=True)), tmp_path / "character.bvh")
    bpy.ops.import_anim.bvh(filepath=str(tmp_path / "character.bvh"))
    return bpy.context.active_object


def _mixamo_fbx(tmp_path) -> bpy.types.Object:
    sk = humanoid(MIXAMO, big=True)
    y_up = frames.YUP_FROM_ZUP  # the data lies Y-up in the armature, as Mixamo's does
    lying = Skeleton(sk.names, sk.parents, quat.rotate(y_up, sk.offsets),
                     {j: quat.rotate(y_up, v) for j, v in sk.end_sites.items()})
    bpy.context.scene.unit_settings.scale_length = 0.01  # centimetres
    obj = armature.build_armature(bpy.context, lying, "mixamo", 1.0)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.export_scene.fbx(filepath=str(tmp_path / "mixamo.fbx"), use_selection=True, object_types={"ARMATURE"},
                             add_leaf_bones=False, axis_forward="Y", axis_up="Z", bake_anim=False)
    _fresh()
    bpy.ops.import_scene.fbx(filepath=str(tmp_path / "mixamo.fbx"), use_manual_orientation=True,
                             axis_forward="-Z", axis_up="Y")
    obj = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    assert np.degrees(obj.rotation_euler.x) == pytest.approx(90.0, abs=1e-3)
    assert tuple(obj.scale) == pytest.approx((0.01, 0.01, 0.01))
    return obj


def _rigify(_tmp_path) -> bpy.types.Object:
    with rigify():
        bpy.ops.object.armature_human_metarig_add()
        return generate_rigify(bpy.context.active_object)


@contextlib.contextmanager
def rigify() -> Iterator[None]:
    """Rigify enabled for the block only (a generated rig needs no add-on)."""
    import addon_utils  # importable once bpy is

    addon_utils.enable("rigify", default_set=True)
    try:
        yield
    finally:
        addon_utils.disable("rigify", default_set=True)


def generate_rigify(metarig: bpy.types.Object) -> bpy.types.Object:
    """The rig Rigify (enabled) generates from ``metarig``; on bpy 4.x the process then ends through
    :func:`end_bpy4_process`."""
    global RIGIFY_GENERATED
    bpy.ops.pose.rigify_generate()
    RIGIFY_GENERATED = True
    return metarig.data.rigify_target_rig


#: Whether this process generated a Rigify rig (on bpy 4.x it must then end through :func:`end_bpy4_process`).
RIGIFY_GENERATED = False


def end_bpy4_process(status: int) -> None:
    """End a bpy 4.x process that generated a Rigify rig, with ``status``, once all its output is written.

    Such a process never exits by itself. bpy 4.5 tears Blender down (``WM_exit``, which among other things stops
    the audio device's delayed-close thread) only when the ``bpy`` module object is freed during the interpreter's
    finalization; after a Rigify generation it is not (Rigify ``exec``s the rig's UI script in a namespace of its
    own whose registered classes Blender keeps; driving the rig leaves another reference held in C), so the C++
    static destructors run with that thread alive and the audio ``GlobalState``'s destructor waits forever on the
    condition variable the thread sleeps on (gdb: ``pthread_cond_destroy`` in ``GlobalState::~GlobalState`` vs
    ``delayed_close_thread_run``). bpy 5.0 exits. So: flush, then ``os._exit`` (Blender's own teardown would not
    have run anyway); the tests' files are all closed by then."""
    import os
    import sys

    if RIGIFY_GENERATED and bpy.app.version < (5, 0, 0):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)


def _built(skeleton: Skeleton, name: str, scale: float) -> bpy.types.Object:
    return armature.build_armature(bpy.context, skeleton, name, scale)


def _ue5_a_pose(_tmp_path) -> bpy.types.Object:
    sk = humanoid(UNREAL, big=True)
    obj = _built(_a_pose(sk, _roles(sk), 40.0), "SK_Mannequin", 0.01)
    obj.rotation_euler = (0.0, 0.0, np.pi)  # facing +Y, as Unreal exports it
    return obj


def _vrm_a_pose(_tmp_path) -> bpy.types.Object:
    sk = humanoid(VRM, big=True)
    return _built(_a_pose(sk, _roles(sk), 30.0), "vroid", 0.01)


def _biped(_tmp_path) -> bpy.types.Object:
    sk = humanoid(BIPED, big=True)
    pos = sk.rest_positions()
    parents = sk.parents.copy()
    neck = sk.index("Bip01 Neck")
    for side in "LR":
        parents[sk.index(f"Bip01 {side} Clavicle")] = neck  # 3ds Max hangs the clavicles on the neck
    offsets = pos - np.where(parents[:, None] >= 0, pos[np.maximum(parents, 0)], 0.0)
    obj = _built(Skeleton(sk.names, parents, offsets, sk.end_sites), "Bip01", 0.0254)  # inches
    holder = bpy.data.objects.new("holder", None)
    bpy.context.collection.objects.link(holder)
    holder.matrix_world = Matrix.Rotation(np.radians(90.0), 4, "Z") @ Matrix.Scale(2.0, 4)
    obj.parent = holder
    return obj


def _roles(sk: Skeleton) -> dict[str, int]:
    from orient2_core.body.retarget import find_roles

    return find_roles(sk)


CHARACTERS = {"bvh_import": _bvh_import, "mixamo_fbx": _mixamo_fbx, "rigify": _rigify, "ue5_a_pose": _ue5_a_pose,
              "vrm_a_pose": _vrm_a_pose, "biped": _biped}


def _world_positions(ch: character.Character) -> np.ndarray:
    bpy.context.view_layer.update()
    m = np.array(ch.obj.matrix_world)
    heads = np.array([ch.obj.pose.bones[n].head for n in ch.skeleton.names])
    return heads @ m[:3, :3].T + m[:3, 3]


def errors_for(name: str, actor: Animation, stance: np.ndarray, tmp_path) -> dict[str, np.ndarray]:
    """Limb-direction errors (frames, segments) of the character ``name``, live and baked."""
    _fresh()
    obj = CHARACTERS[name](tmp_path)
    ch = character.Character(obj, actor.skeleton, source_stance=stance)
    ps, _ = actor.forward_kinematics()
    ref = limb_directions(ps, ch.retarget.source_roles)
    live_frames = list(range(0, actor.n_frames, LIVE_EVERY))
    live = []
    for f in live_frames:
        ch.pose_frame(actor.rotations[f], actor.translations[f])
        live.append(_world_positions(ch))
    out = {"live": direction_errors_deg({k: v[live_frames] for k, v in ref.items()},
                                        limb_directions(np.array(live), ch.retarget.target_roles))}
    ch.bake(actor, "take", frame_start=1.0)
    baked = []
    for f in range(actor.n_frames):
        bpy.context.scene.frame_set(1 + f)
        baked.append(_world_positions(ch))
    out["bake"] = direction_errors_deg(ref, limb_directions(np.array(baked), ch.retarget.target_roles))
    out["warnings"] = ch.warnings
    return out


@pytest.mark.parametrize("name", list(CHARACTERS))
def test_character_limb_directions_match_the_actor_live_and_baked(name, actor, tmp_path):
    anim, stance = actor
    result = errors_for(name, anim, stance, tmp_path)
    for mode in ("live", "bake"):
        e = result[mode]
        assert e.shape[1] >= 9
        assert e.mean() <= 2.0 and np.percentile(e, 95) <= 5.0, (mode, e.mean(), np.percentile(e, 95))
    assert not [w for w in result["warnings"] if "doubtful" in w or "swapped" in w]
