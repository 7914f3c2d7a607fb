"""The add-on's Character on the real bpy wheel: the emulated basestation streams onto the actor rig (the imported
CMU clip) and, through the core retarget, onto a Mixamo-named A-pose character in a rotated, scaled object; Bake
Take bakes the recorded take onto it; Rigify rigs auto-map (generated: the DEF tree; metarig: head on
``spine.006``); a doubtful bone map is a warning, not silence."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
if os.name != "posix":
    pytest.skip("the emulated basestation serves a POSIX pseudo-terminal", allow_module_level=True)

from humanoids import MIXAMO, humanoid  # noqa: E402
from test_addon_live import _run_timer  # noqa: E402
from test_retarget import _a_pose  # noqa: E402
from test_retarget_blender import generate_rigify, rigify  # noqa: E402

import blender_addon  # noqa: E402
from blender_addon import armature, character, live  # noqa: E402
from orient2_core.body.bake import bake  # noqa: E402
from orient2_core.body.retarget import direction_errors_deg, find_roles, limb_directions  # noqa: E402
from orient2_core.body.take import read_take  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"


@pytest.fixture
def scene(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    settings = bpy.context.scene.orient2
    bpy.ops.orient2.import_bvh(filepath=str(CLIP), scale=0.01, with_motion=False)
    assert bpy.ops.orient2.auto_map() == {"FINISHED"}
    # the simulator's subject wears the clip (it holds the first frame, the stance, then walks): human motion
    settings.source, settings.sim_devices, settings.rate_hz, settings.sim_clip = "SIMULATOR", 15, 64.0, str(CLIP)
    settings.take_dir = str(tmp_path)
    sk = humanoid(MIXAMO, big=True)
    ch = armature.build_armature(bpy.context, _a_pose(sk, find_roles(sk), 40.0), "Hero", 1.0)
    ch.rotation_euler = (0.0, 0.0, 1.2)
    ch.scale = (0.01, 0.01, 0.01)
    ch.location = (2.0, 0.0, 0.0)
    settings.character = ch
    yield settings
    blender_addon.unregister()


def _world(obj, names) -> np.ndarray:
    bpy.context.view_layer.update()
    return np.array([obj.matrix_world @ obj.pose.bones[n].head for n in names])


def test_live_and_bake_take_drive_the_character(scene):
    actor, hero = scene.armature, scene.character
    actor_sk, hero_sk = armature.skeleton_from_armature(actor), armature.skeleton_from_armature(hero)
    actor_roles, hero_roles = find_roles(actor_sk), find_roles(hero_sk)
    assert bpy.ops.orient2.connect() == {"FINISHED"}
    session = live.current()
    session.wait_connected()  # Connect returns at once; the rig (and its Character) is attached once connected
    assert isinstance(session.writer, character._AlsoCharacter)
    bpy.ops.orient2.calibrate(countdown_s=0.1, window_s=0.3)
    _run_timer(lambda: session.calibration is not None)
    seen = []

    def compare():
        if session.counters.frames_applied:
            seen.append((_world(actor, actor_sk.names), _world(hero, hero_sk.names)))

    _run_timer(lambda: session.counters.frames_in >= live.SIM_HOLD_S * 64.0)  # the subject starts walking
    assert bpy.ops.orient2.record() == {"FINISHED"}
    start = session.counters.frames_in
    _run_timer(lambda: session.counters.frames_in - start >= 150, check=compare)
    assert bpy.ops.orient2.record() == {"FINISHED"}
    take_path = Path(scene.takes[scene.takes_index].filepath)
    bpy.ops.orient2.disconnect()
    a = np.array([s[0] for s in seen])
    h = np.array([s[1] for s in seen])
    e = direction_errors_deg(limb_directions(a, actor_roles), limb_directions(h, hero_roles))
    assert len(seen) >= 20 and e.mean() <= 2.0 and np.percentile(e, 95) <= 5.0, (e.mean(), np.percentile(e, 95))
    moved = np.degrees(np.arccos(np.clip(np.sum(limb_directions(h, hero_roles)[("left_thigh", "left_shin")][:1]
                                                * limb_directions(h, hero_roles)[("left_thigh", "left_shin")], -1),
                                         -1, 1)))
    assert moved.max() > 2.0  # the stream moves the character: the comparison can fail

    assert bpy.ops.orient2.bake_take() == {"FINISHED"}
    assert hero.animation_data.action.name == take_path.stem
    result = bake(read_take(take_path))
    ps, _ = result.animation.forward_kinematics()
    scene_ = bpy.context.scene
    frames_ = range(0, result.animation.n_frames, 10)
    pos = []
    for f in frames_:
        scene_.frame_set(scene_.frame_start + f)
        pos.append(_world(hero, hero_sk.names))
    e = direction_errors_deg(limb_directions(ps[list(frames_)], find_roles(result.animation.skeleton)),
                             limb_directions(np.array(pos), hero_roles))
    assert e.mean() <= 2.0 and np.percentile(e, 95) <= 5.0
    assert scene_.frame_end - scene_.frame_start + 1 == result.animation.n_frames


def test_character_bone_map_saves_and_loads_back(scene, tmp_path):
    from orient2_core.body.retarget import load_bone_map

    path = tmp_path / "hero.bonemap.json"
    assert bpy.ops.orient2.character_bone_map_save(filepath=str(path)) == {"FINISHED"}
    saved = load_bone_map(path)
    assert saved.bones["left_upper_arm"] == "mixamorig:LeftArm" and saved.bones["chest"] == "mixamorig:Spine2"
    scene.character_bone_map = str(path)
    assert bpy.ops.orient2.character_check() == {"FINISHED"}


def test_a_doubtful_bone_map_is_a_warning(scene):
    scene.character_rest = "T"  # says T-pose; the character rests in a 40° A-pose
    assert bpy.ops.orient2.character_check() == {"FINISHED"}
    ch = character.Character(scene.character, armature.skeleton_from_armature(scene.armature),
                             character.bone_map_of(scene))
    assert any("doubtful" in w for w in ch.warnings)
    scene.character_bone_map = "ue5"
    with pytest.raises(RuntimeError, match="no bone for pelvis"):  # a Mixamo rig has no UE5 bones: an error report
        bpy.ops.orient2.character_check()


def test_rigify_rigs_auto_map(scene):
    with rigify():
        _auto_map_rigify(scene)


def _auto_map_rigify(scene) -> None:
    bpy.ops.object.armature_human_metarig_add()
    meta = bpy.context.active_object
    scene.armature = meta
    assert bpy.ops.orient2.auto_map() == {"FINISHED"}
    head = [row.bone for row in meta.orient2_mapping][2]
    assert head == "spine.006"
    rig = generate_rigify(meta)
    scene.armature = rig
    assert bpy.ops.orient2.auto_map() == {"FINISHED"}
    bones = [row.bone for row in rig.orient2_mapping]
    assert bones[:3] == ["DEF-spine", "DEF-spine.003", "DEF-spine.006"] and all(b.startswith("DEF-") for b in bones)
