"""The add-on's Heading Pose step on the real bpy wheel: the built-in simulator's subject faces 40° east of north,
holds the stance (calibrated assuming north), then lowers both arms; Heading Pose finds the bearing from that, so
the arms are posed lowered about the body's own forward axis, as the subject did — not 40° off. The headless bpy
module runs no event loop, so the test calls the timers (the live session's and the heading window's) itself."""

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
from blender_addon.operators import HeadingWindow  # noqa: E402
from orient2_core.body import stance  # noqa: E402
from orient2_core.body.mapping import suggest_layout  # noqa: E402
from orient2_core.model import quat  # noqa: E402
from orient2_core.model.skeleton import Animation  # noqa: E402

RATE_HZ = 64.0
FACING_DEG = 40.0


def _run(until, timeout_s: float, heading: HeadingWindow | None = None) -> None:
    end = time.monotonic() + timeout_s
    while not until():
        assert time.monotonic() < end, "timed out"
        interval = live._tick()
        if heading is not None and heading.result is None:
            heading.tick()
        time.sleep(interval or 0.0)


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
        assert bpy.ops.orient2.heading_pose(countdown_s=0.1, window_s=0.5) == {"FINISHED"}
        heading = HeadingWindow.current
        assert heading is not None and not bpy.ops.orient2.heading_pose.poll()  # one at a time
        _run(lambda: heading.result is not None, 10.0, heading)
        assert HeadingWindow.current is None
        assert heading.result.startswith("heading"), heading.result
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
    finally:
        blender_addon.unregister()
