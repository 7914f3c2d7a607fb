"""The add-on with a VMC performer as its Source (``vmc://``) and Stream VMC on, on the real bpy wheel and real
loopback UDP: the rig follows the performer like it follows a basestation, the take bakes onto the rig, and every
posed frame goes out to a VMC receiver."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from test_addon_live import _fk_heads, _heads, _pose_checker, _run_timer  # noqa: E402 (the same checks as a basestation take)

import blender_addon  # noqa: E402
from blender_addon import live  # noqa: E402
from orient2_core.body.bake import bake  # noqa: E402
from orient2_core.body.take import read_take  # noqa: E402
from orient2_core.formats.bvh import read_bvh  # noqa: E402
from orient2_core.host import vmc  # noqa: E402
from orient2_core.host.plugins import PluginRunner, PosedFrame  # noqa: E402
from orient2_core.model.skeleton import Animation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
SCALE = 0.01  # as test_addon_live's helpers assume
POS_TOL = 1e-5
RATE_HZ = 64.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _performer(anim: Animation, port: int, hold_s: float, stop: threading.Event) -> threading.Thread:
    """A VMC performer: the clip's first frame for ``hold_s`` (the stance), then the clip, looping, at 64 Hz."""
    def run() -> None:
        runner = PluginRunner([vmc.VmcSender("127.0.0.1", port)], max_queued=64)
        n_hold, n = round(hold_s * RATE_HZ), len(anim.skeleton)
        t0, i = time.perf_counter(), 0
        while not stop.is_set():
            k = max(i - n_hold, 0) % anim.n_frames
            runner.submit(PosedFrame(i / RATE_HZ, time.monotonic(), anim.skeleton, anim.rotations[k],
                                     anim.translations[k, 0], np.zeros(n, bool), 0.05))
            i += 1
            time.sleep(max(0.0, t0 + i / RATE_HZ - time.perf_counter()))
        runner.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_vmc_source_drives_the_rig_records_bakes_and_streams_vmc(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    stop = threading.Event()
    performer = None
    try:
        settings = bpy.context.scene.orient2
        bpy.ops.orient2.import_bvh(filepath=str(CLIP), scale=SCALE, with_motion=False)
        rig = settings.armature
        port = _free_port()
        performer = _performer(read_bvh(CLIP).resampled(RATE_HZ), port, hold_s=2.0, stop=stop)
        receiver = vmc.VmcSource.open("vmc://127.0.0.1:0")  # what a VMC receiver (VSeeFace, EVMC4U) gets
        receiver.start([vmc.DEVICE_IDS[b] for b in vmc.CORE_BONES])
        settings.source, settings.url, settings.rate_hz = "URL", f"vmc://127.0.0.1:{port}", RATE_HZ
        settings.take_dir = str(tmp_path)
        settings.vmc_host, settings.vmc_port, settings.vmc_out = "127.0.0.1", receiver.port, True

        assert bpy.ops.orient2.connect() == {"FINISHED"}
        session = live.current()
        session.wait_connected()  # Connect returns at once; the timer finishes the connection
        assert {vmc.DEVICE_IDS[b] for b in vmc.CORE_BONES} <= set(session.addresses)
        assert bpy.ops.orient2.auto_map() == {"FINISHED"}  # each VMC bone on its joint
        rows = {row.device: row.bone for row in rig.orient2_mapping}
        assert rows[vmc.DEVICE_IDS["LeftLowerArm"]] == "LeftForeArm" and rows[vmc.DEVICE_IDS["Hips"]] == "Hips"
        assert bpy.ops.orient2.use_rig() == {"FINISHED"}
        bpy.ops.orient2.calibrate(countdown_s=0.1, window_s=0.4)
        _run_timer(lambda: session.calibration is not None)

        skeleton, names = session.skeleton, session.skeleton.names
        checked: list[int] = []
        pose_matches_core = _pose_checker(session, rig, checked)  # the rig's pose is the core's pose of the frame

        assert bpy.ops.orient2.record() == {"FINISHED"}
        take_path = session.take_path
        start_in = session.counters.frames_in
        _run_timer(lambda: session.counters.frames_in - start_in >= 150, check=pose_matches_core)
        assert bpy.ops.orient2.record() == {"FINISHED"}
        assert len(checked) >= 10 and session.counters.loss_fraction < 0.02
        sent = {name: r["handled"] for name, r in session.capture.plugin_report().items() if name.startswith("vmc:")}
        assert "127.0.0.1" in session.vmc_status
        assert bpy.ops.orient2.disconnect() == {"FINISHED"}
        time.sleep(0.2)
        out = [f for f in receiver.frames(seconds=0.1) if f.received]
        receiver.close()
        (n_sent,) = sent.values()
        assert n_sent >= 150 and len(out) >= 0.95 * n_sent and all(not f.missing for f in out)

        assert session.wait_closed()  # the take's journal has written its last frames
        take = read_take(take_path)
        assert take.n_frames >= 150 and len(take.calibrations) == 1 and take.skeleton.names == names
        core = bake(take).animation
        scene = bpy.context.scene
        scene.render.fps, scene.render.fps_base = round(RATE_HZ), 1.0
        assert bpy.ops.orient2.bake_take(push_to_nla=False) == {"FINISHED"}
        want = _fk_heads(core)
        for i in (0, core.n_frames // 2, core.n_frames - 1):
            scene.frame_set(scene.frame_start + i)
            np.testing.assert_allclose(_heads(rig, names), want[i], atol=POS_TOL * skeleton.height() * SCALE)
        # and the bake is the performer's motion: the moving clip, not the held stance
        pos, _ = core.forward_kinematics()
        assert np.ptp(pos[:, names.index("LeftHand")], axis=0).max() > 0.05 * skeleton.height()
    finally:
        stop.set()
        if performer is not None:
            performer.join(timeout=5)
        blender_addon.unregister()
