"""Live capture end to end on the real bpy wheel: the emulated basestation on a real pty, the add-on's timer, the rig.

The headless bpy module runs no event loop, so the tests call the registered timer callback (``live._tick``) the
way Blender's main loop would; Connect returns at once and the timer finishes it. Poses are checked against the
core for the same frames: ``stance.pose`` of the frame's device quaternions, then forward kinematics (converted to
Z-up, scaled) — tolerance ``POS_TOL × height`` as in test_addon.py (float32 pose channels and matrices).
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
if os.name != "posix":
    pytest.skip("the emulated basestation serves a POSIX pseudo-terminal", allow_module_level=True)

import blender_addon  # noqa: E402
from blender_addon import live  # noqa: E402
from orient2_core.body import stance  # noqa: E402
from orient2_core.body.bake import bake  # noqa: E402
from orient2_core.body.take import read_take  # noqa: E402
from orient2_core.formats import exporters  # noqa: E402
from orient2_core.model import frames  # noqa: E402
from orient2_core.model.skeleton import Animation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
SCALE = 0.01
POS_TOL = 1e-5
RATE_HZ = 64.0


@pytest.fixture
def rig(tmp_path):
    """Factory-empty scene, add-on registered, the shipped clip's rig auto-mapped, takes written to tmp_path."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    settings = bpy.context.scene.orient2
    bpy.ops.orient2.import_bvh(filepath=str(CLIP), scale=SCALE, with_motion=False)
    assert bpy.ops.orient2.auto_map() == {"FINISHED"}
    settings.source, settings.sim_devices, settings.rate_hz = "SIMULATOR", 15, RATE_HZ
    settings.take_dir = str(tmp_path)
    yield settings.armature
    blender_addon.unregister()
    assert not bpy.app.timers.is_registered(live._tick)


def _run_timer(until, timeout_s: float = 20.0, check=None) -> None:
    """Call the timer callback like Blender's main loop until ``until()`` holds."""
    end = time.monotonic() + timeout_s
    while not until():
        assert time.monotonic() < end, "timed out waiting for the live session"
        assert bpy.app.timers.is_registered(live._tick)
        interval = live._tick()
        if check is not None:
            check()
        time.sleep(interval or 0.0)


def _connect() -> live.LiveSession:
    """Connect as the button does: the operator returns at once ("connecting"); the timer finishes it."""
    t0 = time.perf_counter()
    assert bpy.ops.orient2.connect() == {"FINISHED"}
    blocked_s = time.perf_counter() - t0
    session = live.current()
    assert session.status == "connecting" and blocked_s < 0.25, blocked_s  # the emulator starts off the main thread
    _run_timer(lambda: session.status != "connecting", timeout_s=60.0)
    assert session.status == "streaming", session.error
    return session


def _heads(obj, names) -> np.ndarray:
    bpy.context.view_layer.update()
    return np.array([obj.matrix_world @ obj.pose.bones[n].head for n in names])


def _fk_heads(anim: Animation) -> np.ndarray:
    pos, _ = anim.forward_kinematics()
    return frames.convert_vectors(frames.ZUP_FROM_YUP, pos) * SCALE


def _pose_checker(session, rig, checked: list):
    """A timer check: the rig's bone heads equal the core's FK of ``stance.pose`` for the newest complete frame
    (frame numbers checked go into ``checked``)."""
    skeleton = session.skeleton

    def pose_matches_core():
        frame = session.last_frame
        if frame is None or frame.number in checked or session.counters.frames_applied == 0:
            return
        q = frame.quat[session.columns]
        if np.isnan(q).any():
            return
        local, _ = stance.pose(skeleton, session.calibration, q[None])
        anim = Animation(skeleton, local, session.calibration.stance_translations[None], RATE_HZ)
        np.testing.assert_allclose(_heads(rig, skeleton.names), _fk_heads(anim)[0],
                                   atol=POS_TOL * skeleton.height() * SCALE)
        checked.append(frame.number)

    return pose_matches_core


def test_stream_calibrate_record_bake_export(rig, tmp_path):
    session = _connect()
    assert len(session.devices) == 15 and session.rig == rig
    assert len(session.statuses) == 15 and all(s.battery_mv > 0 for s in session.statuses.values())
    skeleton, names = session.skeleton, session.skeleton.names
    height = skeleton.height() * SCALE

    bpy.ops.orient2.calibrate(countdown_s=0.1, window_s=0.3)
    _run_timer(lambda: session.calibration is not None)
    assert rig.get(live.CALIBRATION_PROP)  # stored with the rig, offsets in the mapping rows
    row = rig.orient2_mapping[0]
    np.testing.assert_allclose(tuple(row.offset), session.calibration.sensor_to_segment[0], atol=1e-6)

    checked = []
    pose_matches_core = _pose_checker(session, rig, checked)

    assert bpy.ops.orient2.record() == {"FINISHED"}
    take_path = session.take_path
    start_in = session.counters.frames_in
    _run_timer(lambda: session.counters.frames_in - start_in >= 220, check=pose_matches_core)
    assert bpy.ops.orient2.record() == {"FINISHED"}  # stop
    c = session.counters
    assert len(checked) >= 20 and c.frames_applied >= 20
    assert c.queue_ms >= 0 and c.apply_ms > 0
    assert c.link_latency_p50_ms is not None and 0 < c.link_latency_p50_ms < 1000
    assert 0.0 <= c.loss_fraction < 0.05 and set(c.loss_per_device(session.addresses)) == set(session.addresses)
    t0 = time.perf_counter()
    assert bpy.ops.orient2.disconnect() == {"FINISHED"}
    assert time.perf_counter() - t0 < 0.25  # the link and the emulator stop on a worker thread
    assert live.current() is None and not bpy.app.timers.is_registered(live._tick)
    assert session.wait_closed() and session.simulator.poll() is not None  # the emulator ended with the session

    take = read_take(take_path)
    assert take.n_frames >= 220 and take.skeleton.names == names and len(take.calibrations) == 1
    assert take.link_stats[-1]["end_reason"] == "stop"
    assert "device_filter" not in take.meta  # asked at Connect: the clip-less simulator's devices cannot say
    # on the basestation's capture clock, like `orient2 record`'s takes: one frame period apart, marks inside
    np.testing.assert_allclose(np.diff(take.frame_time_s), 1 / take.rate_hz, atol=1e-6)
    # recording starts between timer ticks: after the last frame shown, so just before the first frame journalled
    assert take.marks["capture_start"] == pytest.approx(take.frame_time_s[0] - 1 / take.rate_hz, abs=1e-6)
    scene = bpy.context.scene
    assert [t.filepath for t in scene.orient2.takes] == [str(take_path)]
    core = bake(take).animation  # the core's bake of the same take: what the Action must reproduce
    assert core.rate_hz == RATE_HZ
    scene.render.fps, scene.render.fps_base = round(RATE_HZ), 1.0  # one key per scene frame
    assert bpy.ops.orient2.bake_take(push_to_nla=False) == {"FINISHED"}
    assert rig.animation_data.action.name == take_path.stem
    want = _fk_heads(core)
    for i in (0, core.n_frames // 3, core.n_frames - 1):
        scene.frame_set(scene.frame_start + i)
        np.testing.assert_allclose(_heads(rig, names), want[i], atol=POS_TOL * height)

    scene.frame_end = scene.frame_start + core.n_frames - 1
    pos_core, _ = core.forward_kinematics()
    for suffix, fmt in ((".bvh", "BVH"), (".usda", "USD")):
        out = tmp_path / f"take{suffix}"
        assert bpy.ops.orient2.export(filepath=str(out), format=fmt) == {"FINISHED"}
        back = exporters.read_animation(out)
        assert back.skeleton.names == names
        pos_back, _ = back.forward_kinematics()
        assert back.n_frames == core.n_frames and back.rate_hz == pytest.approx(RATE_HZ)
        # BVH keeps 6 decimals, Blender float32: 1e-4 of the height bounds both
        np.testing.assert_allclose(pos_back, pos_core, atol=1e-4 * skeleton.height())


def _listed(path) -> bool:
    return str(path) in [t.filepath for t in bpy.context.scene.orient2.takes]


def test_link_lost_mid_take_keeps_what_was_recorded(rig):
    session = _connect()
    assert bpy.ops.orient2.record() == {"FINISHED"}
    take_path, before = session.take_path, session.counters.frames_in  # frames streamed before Record
    _run_timer(lambda: session.counters.frames_in - before >= 50)
    os.kill(session.simulator.pid, signal.SIGKILL)  # the basestation vanishes mid-take
    end = time.monotonic() + 20
    while live._tick() is not None:
        assert time.monotonic() < end, "the session never noticed the link loss"
        time.sleep(0.01)
    assert session.status == "link lost" and session.error and not session.recording
    assert _listed(take_path) and session.last_take.reason == "link lost"
    received = session.counters.frames_in - before
    bpy.ops.orient2.disconnect()
    assert live.current() is None and session.wait_closed()
    take = read_take(take_path)
    assert not take.recovered and take.n_frames == received == session.last_take.frames >= 50
    assert take.link_stats[-1]["end_reason"] == "link lost" and "capture_end" in take.marks


def test_reconnecting_ends_the_take_and_keeps_it_listed(rig):
    session = _connect()
    bpy.ops.orient2.record()
    take_path, before = session.take_path, session.counters.frames_in
    _run_timer(lambda: session.counters.frames_in - before >= 30)
    received = session.counters.frames_in - before
    assert not bpy.ops.orient2.connect.poll()  # greyed out while connected; a script can still reconnect:
    settings = bpy.context.scene.orient2
    again = live.start_simulator(settings.sim_devices, settings.rate_hz, settings.sim_clip)
    _run_timer(lambda: again.status != "connecting", timeout_s=60.0)  # the old session ended, its take with it
    assert again is not session and session.wait_closed() and session.simulator.poll() is not None
    assert _listed(take_path)
    take = read_take(take_path)
    assert take.n_frames == received and take.link_stats[-1]["end_reason"] == "reconnect"
    bpy.ops.orient2.disconnect()


def test_loading_another_file_ends_the_session_and_keeps_the_take(rig, tmp_path):
    session = _connect()
    bpy.ops.orient2.record()
    take_path, before = session.take_path, session.counters.frames_in
    _run_timer(lambda: session.counters.frames_in - before >= 30)
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    assert live.current() is None and not bpy.app.timers.is_registered(live._tick)
    assert session.wait_closed() and session.simulator.poll() is not None
    take = read_take(take_path)
    assert take.n_frames == session.counters.frames_in - before >= 30
    assert take.link_stats[-1]["end_reason"] == "file change"
    assert _listed(take_path)  # listed when it started, so the saved file has it
    assert bpy.context.scene.orient2.armature.orient2_mapping[0].bone  # the mapping came back with the rig


def test_calibrating_while_recording_writes_the_stance_into_the_take(rig):
    session = _connect()
    bpy.ops.orient2.record()
    take_path = session.take_path
    bpy.ops.orient2.calibrate(countdown_s=0.2, window_s=0.3)
    _run_timer(lambda: session.calibration is not None)
    calibrated_at = session.counters.frames_in
    _run_timer(lambda: session.counters.frames_in >= calibrated_at + 30)
    bpy.ops.orient2.record()
    bpy.ops.orient2.disconnect()
    assert session.wait_closed()
    take = read_take(take_path)
    assert take.marks["capture_start"] <= take.marks["stance_start"] < take.marks["stance_end"]
    assert take.marks["stance_end"] <= take.marks["capture_end"]
    assert len(take.calibrations) == 1 and take.calibrations[0].valid_from_s == pytest.approx(
        take.marks["stance_end"])
    baked = bake(take)  # the core bakes the take from its own calibration
    norms = np.linalg.norm(baked.animation.rotations, axis=-1)
    assert baked.animation.n_frames > 20 and np.allclose(norms, 1.0), "frames before the calibration were not posed"


def test_a_failing_take_write_stops_recording_but_not_streaming(rig):
    session = _connect()
    bpy.ops.orient2.record()
    take_path = session.take_path
    journal = session.capture.journal
    _run_timer(lambda: session.counters.frames_in >= 20 and journal._writer is not None)
    os.close(journal._writer._fd)  # the take's file goes away under the writer (like a full or unplugged disk)
    _run_timer(lambda: not session.recording)
    assert session.error.startswith("recording stopped") and session.status == "streaming"
    assert session.last_take.reason == "error" and _listed(take_path)
    before = session.counters.frames_in
    _run_timer(lambda: session.counters.frames_in >= before + 20)  # the timer is still alive and streaming
    bpy.ops.orient2.disconnect()
    assert session.wait_closed()
    take = read_take(take_path)  # what was written before the failure
    assert 1 <= take.n_frames < before and take.device_ids == session.addresses


def test_auto_map_with_fewer_discovered_devices_drives_the_rig(rig):
    """Six devices discovered: auto-map gives them the trunk, head and upper legs; the rest follows."""
    bpy.context.scene.orient2.sim_devices = 6
    session = _connect()  # the 15-device mapping does not fit: the rig is not driven
    assert session.rig is None and session.addresses == (1, 2, 3, 4, 5, 6) and "not driven" in session.error
    assert bpy.ops.orient2.auto_map() == {"FINISHED"}
    assert {row.device: row.bone for row in rig.orient2_mapping} == {
        1: "Hips", 2: "Spine1", 3: "Head", 4: "LeftUpLeg", 5: "LeftLeg", 6: "RightUpLeg"}
    assert bpy.ops.orient2.use_rig() == {"FINISHED"}
    bpy.ops.orient2.calibrate(countdown_s=0.05, window_s=0.2)
    _run_timer(lambda: session.calibration is not None)
    checked = []
    start_in = session.counters.frames_in
    _run_timer(lambda: session.counters.frames_in - start_in >= 40, check=_pose_checker(session, rig, checked))
    assert len(checked) >= 5
    bpy.ops.orient2.disconnect()


_QUIT_SCRIPT = """
import sys, time
import bpy
import blender_addon
from blender_addon import live
bpy.ops.wm.read_factory_settings(use_empty=True)
blender_addon.register()
settings = bpy.context.scene.orient2
bpy.ops.orient2.import_bvh(filepath=sys.argv[1], scale=0.01, with_motion=False)
bpy.ops.orient2.auto_map()
settings.source, settings.sim_devices = "SIMULATOR", 15  # take folder left empty: the default one
bpy.ops.orient2.connect()
session = live.current()
while session.status == "connecting":
    time.sleep(live._tick() or 0.01)
bpy.ops.orient2.record()
before = session.counters.frames_in
while session.counters.frames_in - before < 60:
    time.sleep(live._tick() or 0.01)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])
print("TAKE", session.take_path, "TEMP", bpy.app.tempdir, "FRAMES", session.counters.frames_in - before, flush=True)
"""  # ... and quits while recording

_REOPEN_SCRIPT = """
import sys
import bpy
import blender_addon
blender_addon.register()
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
for take in bpy.context.scene.orient2.takes:
    print("LISTED", take.filepath, flush=True)
blender_addon.unregister()
"""


def test_a_take_recording_at_quit_is_in_the_default_folder_and_listed_in_a_new_blender(rig, tmp_path):
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(REPO), "BLENDER_USER_RESOURCES": str(tmp_path / "user")}
    blend = tmp_path / "quit.blend"
    log = tmp_path / "quit.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-c", _QUIT_SCRIPT, str(CLIP), str(blend)], env=env, stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            proc.wait(timeout=120 if bpy.app.version >= (5, 0, 0) else 45)
        except subprocess.TimeoutExpired:
            # bpy 4.5's module hangs after its leak report when it exits with an add-on still registered (so does
            # main's add-on); the take was ended before that, which is what is checked below
            assert bpy.app.version < (5, 0, 0), "the Blender process did not quit"
            proc.kill()
            proc.wait()
    run = subprocess.CompletedProcess(proc.args, proc.returncode, log.read_text(), "")
    words = run.stdout.split("TAKE ", 1)[1].split()
    take_path, temp_dir, frames_seen = Path(words[0]), words[2], int(words[4])
    assert take_path.parent == tmp_path / "user" / "datafiles" / "orient2" / "takes"  # persistent, not temp
    assert not str(take_path).startswith(temp_dir)
    assert proc.returncode != 0 or not Path(temp_dir).exists()  # Blender's temp folder is gone after it quit
    take = read_take(take_path)
    assert not take.recovered and take.n_frames == frames_seen >= 60  # every frame fed before the quit
    assert take.link_stats[-1]["end_reason"] == "quit" and "capture_end" in take.marks
    reopen = subprocess.run([sys.executable, "-c", _REOPEN_SCRIPT, str(blend)], env=env, capture_output=True,
                            text=True, timeout=120, check=True)
    assert f"LISTED {take_path}" in reopen.stdout.splitlines()


def test_the_built_in_simulator_holds_the_stance_so_calibrate_then_record_reproduces_the_clip(rig):
    """The clip-driven simulator: its subject holds the clip's first frame, then plays the clip. Calibrate during
    the hold (the stance is that frame), record across the clip: the take baked at the clip's instants gives the
    clip's segment orientations."""
    from orient2_core.body.mapping import suggest_mapping
    from orient2_core.formats.bvh import read_bvh
    from orient2_core.sim.simulation import fidelity

    settings = bpy.context.scene.orient2
    settings.sim_clip = str(CLIP)
    hold_s = 3.0
    t0 = time.perf_counter()
    session = live.start_simulator(15, RATE_HZ, str(CLIP), hold_s=hold_s)
    assert time.perf_counter() - t0 < 0.25  # the devices' filters are built off the main thread
    session.set_rig(rig)
    _run_timer(lambda: session.status != "connecting", timeout_s=90.0)
    assert session.status == "streaming", session.error
    bpy.ops.orient2.calibrate(countdown_s=0.1, window_s=0.5)
    _run_timer(lambda: session.calibration is not None, timeout_s=hold_s)
    assert session.last_frame is None or session.last_frame.sample_time_s[0] < hold_s  # still in the hold
    assert bpy.ops.orient2.record() == {"FINISHED"}
    clip = read_bvh(CLIP)
    take_path = session.take_path
    _run_timer(lambda: np.nanmin(session.capture.last_frame.sample_time_s) > hold_s + clip.duration_s + 0.1,
               timeout_s=hold_s + clip.duration_s + 10)
    bpy.ops.orient2.record()
    bpy.ops.orient2.disconnect()
    assert session.wait_closed()
    take = read_take(take_path)
    offset = np.nanmedian(take.sample_time_s - take.frame_time_s[:, None])  # device clock - capture clock
    times = hold_s - offset + np.arange(clip.n_frames) / clip.rate_hz
    baked = bake(take, times_s=times).animation
    fid = fidelity(clip, Animation(clip.skeleton, baked.rotations, baked.translations, clip.rate_hz),
                   suggest_mapping(clip.skeleton))
    print(f"live built-in simulator vs clip: rotation mean {fid.rot_mean_deg:.2f} deg, p95 {fid.rot_p95_deg:.2f}")
    assert fid.rot_mean_deg < 4.0 and fid.rot_p95_deg < 8.0
