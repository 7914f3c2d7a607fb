"""The add-on's Heading Pose step on the real bpy wheel: the built-in simulator's subject faces 40° east of north,
holds the stance (calibrated assuming north), then lowers both arms; Heading Pose finds the bearing from that, so
the arms are posed lowered about the body's own forward axis, as the subject did — not 40° off — from every frame
of the window, and a take recording meanwhile journals the window and the calibration. The headless bpy module
runs no event loop, so the test calls the live session's timer itself."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
if os.name != "posix":
    pytest.skip("the emulated basestation serves a POSIX pseudo-terminal", allow_module_level=True)

from test_record_heading import CLIP, _subject  # noqa: E402

import blender_addon  # noqa: E402
from blender_addon import live  # noqa: E402
from orient2_core.body import stance  # noqa: E402
from orient2_core.body.mapping import suggest_layout  # noqa: E402
from orient2_core.body.take import read_take  # noqa: E402
from orient2_core.model import quat  # noqa: E402
from orient2_core.model.skeleton import Animation  # noqa: E402

RATE_HZ = 64.0
FACING_DEG = 40.0


def _run(until, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while not until():
        assert time.monotonic() < end, "timed out"
        time.sleep(live._tick() or 0.0)


def _arm_error_deg(session, calibration, q) -> float:
    """Worst angle of the two upper arms posed through ``calibration`` from the device frame ``q`` against the
    model's heading pose."""
    skeleton = session.skeleton
    local, _ = stance.pose(skeleton, calibration, q[None])
    _, world = Animation(skeleton, local, calibration.stance_translations[None], RATE_HZ).forward_kinematics()
    rest = stance.stance_pose(skeleton)
    _, model = Animation(skeleton, stance.second_stance(skeleton, rest)[0][None], rest[1][None],
                         RATE_HZ).forward_kinematics()
    layout = suggest_layout(skeleton)
    arms = [skeleton.index(layout[f"{s}_upper_arm"]) for s in ("left", "right")]
    hips = world[0, 0]  # relative to the pelvis: the subject's facing drops out
    rel = quat.multiply(quat.conjugate(hips), world[0, arms])
    return float(np.degrees(quat.angle_between(rel, quat.multiply(quat.conjugate(model[0, 0]), model[0, arms]))).max())


def test_heading_pose_operator_finds_the_bearing_and_fixes_the_straps(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    try:
        settings = bpy.context.scene.orient2
        settings.take_dir = str(tmp_path)
        bpy.ops.orient2.import_bvh(filepath=str(CLIP), scale=0.01, with_motion=False)
        assert bpy.ops.orient2.auto_map() == {"FINISHED"}
        assert not bpy.ops.orient2.heading_pose.poll()  # not streaming yet
        clip = tmp_path / "subject.bvh"
        _subject(clip, 0.3)  # after the simulator's hold: 0.3 s more stance, the arms down over 1 s, then held
        hold_s = 3.0
        session = live.start_simulator(15, RATE_HZ, str(clip), hold_s=hold_s)
        session.set_rig(settings.armature)
        _run(lambda: session.status != "connecting", 90.0)
        assert session.status == "streaming", session.error
        session.capture.stance = None  # the rig's rest pose, facing north: the subject's 40° goes into the straps
        assert not bpy.ops.orient2.heading_pose.poll()  # not calibrated yet
        bpy.ops.orient2.calibrate(countdown_s=0.1, window_s=0.5)
        _run(lambda: session.calibration is not None, hold_s)
        assert session.capture.last_frame.sample_time_s[0] < hold_s  # calibrated during the hold
        stance_only = session.calibration
        _run(lambda: np.nanmin(session.capture.last_frame.sample_time_s) > hold_s + 1.6, 10.0)  # the arms are down
        assert bpy.ops.orient2.heading_pose.poll()
        assert bpy.ops.orient2.record() == {"FINISHED"}
        take_path = session.take_path
        assert bpy.ops.orient2.heading_pose(countdown_s=0.1, window_s=0.5) == {"FINISHED"}
        assert not bpy.ops.orient2.heading_pose.poll()  # one at a time
        assert session.calibration_state.startswith("heading pose: ")
        _run(lambda: session.heading_result is not None, 10.0)
        assert session.heading_result.startswith("heading"), session.heading_result
        n_frames = int(session.heading_result.split(" from ")[1].split()[0])
        assert n_frames >= 0.5 * RATE_HZ - 2  # every frame of the window, not one per timer tick
        assert bpy.ops.orient2.record() == {"FINISHED"}
        cal = session.calibration
        assert cal is not stance_only and math.degrees(cal.heading_rad) == pytest.approx(FACING_DEG, abs=2.0)
        assert cal.extra["heading_residual_deg"] < 2.0
        stored = live.rig_calibration(settings.armature, session.skeleton, session.mapping)
        assert stored is not None and stored.heading_rad == pytest.approx(cal.heading_rad)
        q = session.capture.last_frame.quat[session.columns]
        assert _arm_error_deg(session, cal, q) < 3.0  # the arms lowered about the body's forward axis
        assert _arm_error_deg(session, stance_only, q) > 10.0  # the stance alone: lowered about an axis 40° off
        bpy.ops.orient2.disconnect()
        assert session.wait_closed()
        take = read_take(take_path)
        start, end = take.marks["heading_start"], take.marks["heading_end"]
        assert 0.5 - 2 / RATE_HZ <= end - start <= 0.5 and len(take.calibrations) == 2  # the stance's, then this
        assert take.calibrations[-1].heading_rad == pytest.approx(cal.heading_rad)
    finally:
        blender_addon.unregister()
