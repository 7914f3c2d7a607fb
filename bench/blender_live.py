"""Live capture on the bpy wheel: the per-frame apply cost, and main-thread stalls of a whole live session.

**apply** (20 devices on 20 bones): *ours* is what the add-on's timer does per displayed frame — the capture
engine takes the frame (``Capture.feed``: counters, the core's single-frame posing ``stance.Poser.pose_frame``
with the calibration applied and missing samples held) and the add-on writes the newest pose in one
``foreach_set`` (``live.RigPoser.write``); shown with its two parts (core posing alone; the add-on's write). For
reference, the core's batch function ``stance.pose`` called on one frame, and the floor measured in the same
run: setting 20 pose bones' ``rotation_quaternion`` one by one. Both with and without ``view_layer.update()``.
Goal: ours ≤ 0.1 ms per frame.

**stall** (``--stall-s``, default 60; 0 skips it): the add-on's real session on the CMU clip's rig — Connect to
the built-in simulator (15 clip-driven devices in a subprocess), Calibrate, Record for ``--stall-s`` seconds,
Stop, Disconnect — with ``--load`` CPU-bound processes beside it (default 2: a loaded 2-core machine). Blender's
main loop is played by calling the add-on's timer callback (``live._tick``) at the interval it asks for. Reported:
each operator's main-thread block, the timer callback's p50 / p99 / max duration and their ratio to a 60 Hz frame
period (16.7 ms), frames received vs recorded. Baseline in the same run: the time from Connect until streaming,
which is what Connect blocked before it moved to a worker thread. Also the garbage collector's collections and
longest pause in the recording minute (its own callbacks), and each callback's own CPU time beside its wall time
(a slow callback that used little CPU was preempted, not busy). Goals: callback p99 ≤ 4 ms, max ≤ 16 ms,
Connect ≤ 50 ms.

    .venv/bin/python bench/blender_live.py [--frames 2000] [--stall-s 60] [--load 2] [--no-gc-freeze] [--json]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from blender_bake import N_BONES, bench_rig

import blender_addon
from blender_addon import live
from orient2_core.body import stance
from orient2_core.body.mapping import Mapping
from orient2_core.body.take import read_take
from orient2_core.host.capture import Capture
from orient2_core.host.network import Frame
from orient2_core.model import quat

CLIP = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"
FRAME_PERIOD_MS = 1000.0 / 60.0


def _per_frame_us(fn, frames) -> float:
    """Best of 5 passes of the mean cost of ``fn(frame)`` over all frames, in µs (the machine is shared)."""
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for q in frames:
            fn(q)
        best = min(best, (time.perf_counter() - t0) / len(frames))
    return best * 1e6


def apply_bench(n_frames: int) -> dict:
    skel, obj = bench_rig()
    ids = tuple(range(N_BONES, 0, -1))  # capture order: reversed against the mapping's
    mapping = Mapping({j + 1: name for j, name in enumerate(skel.names)})
    rng = np.random.default_rng(3)
    calibration = stance.calibrate(skel, mapping, quat.normalize(rng.normal(size=(32, N_BONES, 4))))
    q = quat.normalize(rng.normal(size=(n_frames, N_BONES, 4)))
    q[rng.random(q.shape[:2]) < 0.02] = np.nan  # 2 % missing samples, held by the poser
    q[0] = quat.normalize(rng.normal(size=(N_BONES, 4)))
    frames = []
    for k in range(n_frames):
        gone = np.isnan(q[k, :, 0])
        frames.append(Frame(k, k / 64.0, k / 64.0, ids, np.where(gone, np.nan, k / 64.0), q[k],
                            tuple(d for d, g in zip(ids, gone, strict=True) if g)))
    capture = Capture(ids, 64.0, skeleton=skel, mapping=mapping, calibration=calibration, live_pose=True)
    writer = live.RigPoser(obj, skel)
    columns = capture.columns
    view_layer = bpy.context.view_layer
    bones = list(obj.pose.bones)

    def ours(frame):
        capture.feed([frame])
        writer.write(capture.posed.local_q)

    def ours_update(frame):
        ours(frame)
        view_layer.update()

    core = stance.Poser(skel, calibration)

    def core_pose(frame):
        c = frame.quat[columns]
        core.pose_frame(c, np.isnan(c[:, 0]))

    def batch_pose(frame):
        stance.pose(skel, calibration, np.nan_to_num(frame.quat[columns], nan=0.5)[None])

    local = [core.pose_frame(np.nan_to_num(f.quat[columns], nan=0.5))[0] for f in frames]
    clean = np.nan_to_num(q, nan=0.5)

    def raw(qs):
        for pb, r in zip(bones, qs, strict=True):
            pb.rotation_quaternion = r

    def raw_update(qs):
        raw(qs)
        view_layer.update()

    return {
        "blender": bpy.app.version_string, "bones": N_BONES, "frames": n_frames,
        "ours_us": _per_frame_us(ours, frames),
        "core_pose_us": _per_frame_us(core_pose, frames),
        "core_batch_pose_one_frame_us": _per_frame_us(batch_pose, frames[:200]),
        "ours_with_update_us": _per_frame_us(ours_update, frames),
        "addon_write_us": _per_frame_us(writer.write, local),
        "raw_set_us": _per_frame_us(raw, clean),
        "raw_set_with_update_us": _per_frame_us(raw_update, clean),
    }


def _timed(fn) -> tuple[object, float]:
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


class _GcPauses:
    """The garbage collector's pauses (ms, generation), from its own callbacks."""

    def __init__(self) -> None:
        self.pauses: list[tuple[float, int]] = []
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.pauses.append(((time.perf_counter() - self._t0) * 1e3, int(info["generation"])))


def _drive(until, timeout_s: float, ticks: list[tuple[float, float, int, float]]) -> None:
    """Play Blender's main loop: call the timer at the interval it asks for, timing each call (wall and the main
    thread's own CPU time, ms, and the frames it handled)."""
    end = time.monotonic() + timeout_s
    session = live.current()
    due = None
    while not until():
        if time.monotonic() > end:
            raise SystemExit("timed out driving the live session")
        n0 = session.counters.frames_in
        c0, t0 = time.thread_time(), time.perf_counter()
        late = 0.0 if due is None else (t0 - due) * 1e3
        interval = live._tick()
        t1 = time.perf_counter()
        ticks.append(((t1 - t0) * 1e3, (time.thread_time() - c0) * 1e3, session.counters.frames_in - n0, late))
        if interval is None:
            raise SystemExit(f"the live session ended: {live.current() and live.current().error}")
        due = t1 + interval
        time.sleep(interval)


def stall_bench(seconds: float, load: int) -> dict:
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(load)]
    try:
        with tempfile.TemporaryDirectory(prefix="orient2-live-") as tmp:
            bpy.ops.wm.read_factory_settings(use_empty=True)
            blender_addon.register()
            try:
                return _session(seconds, load, Path(tmp))
            finally:
                blender_addon.unregister()
    finally:
        for p in burners:
            p.send_signal(signal.SIGKILL)
            p.wait()


def _session(seconds: float, load: int, tmp: Path) -> dict:
    settings = bpy.context.scene.orient2
    bpy.ops.orient2.import_bvh(filepath=str(CLIP), scale=0.01, with_motion=False)
    bpy.ops.orient2.auto_map()
    settings.source, settings.sim_devices, settings.sim_clip, settings.take_dir = "SIMULATOR", 15, str(CLIP), str(tmp)
    ticks: list[tuple[float, float, int, float]] = []
    t_connect = time.perf_counter()
    _, connect_ms = _timed(bpy.ops.orient2.connect)
    session = live.current()
    _drive(lambda: session.status != "connecting", 120.0, ticks)
    until_streaming_ms = (time.perf_counter() - t_connect) * 1e3
    _, calibrate_ms = _timed(lambda: bpy.ops.orient2.calibrate(countdown_s=0.2, window_s=1.0))
    calibrating: list[tuple[float, float, int, float]] = []
    _drive(lambda: session.calibration is not None, 10.0, calibrating)  # its last callback calibrates
    _, record_ms = _timed(bpy.ops.orient2.record)
    take_path = session.take_path
    ticks.clear()  # the figure: the recording minute
    frames0 = session.counters.frames_in
    end = time.monotonic() + seconds
    gc_pauses = _GcPauses()
    gc.callbacks.append(gc_pauses)
    try:
        _drive(lambda: time.monotonic() >= end, seconds + 10, ticks)
    finally:
        gc.callbacks.remove(gc_pauses)
    frames_in = session.counters.frames_in - frames0
    _, stop_ms = _timed(bpy.ops.orient2.record)
    _, disconnect_ms = _timed(bpy.ops.orient2.disconnect)
    session.wait_closed()
    take = read_take(take_path)
    t, cpu, n, late = np.array(ticks).T
    worst = int(np.argmax(t))
    return {
        "blender": bpy.app.version_string, "devices": len(session.devices), "seconds": seconds, "load": load,
        "cpus": os.cpu_count(), "loadavg_1min": round(os.getloadavg()[0], 2),
        "connect_block_ms": round(connect_ms, 2), "connect_until_streaming_ms": round(until_streaming_ms, 1),
        "calibrate_block_ms": round(calibrate_ms, 2), "record_block_ms": round(record_ms, 2),
        "calibrating_tick_max_ms": round(max(c[0] for c in calibrating), 3),
        "calibrating_tick_last_ms": round(calibrating[-1][0], 3),
        "stop_block_ms": round(stop_ms, 2), "disconnect_block_ms": round(disconnect_ms, 2),
        "ticks": int(t.size), "tick_p50_ms": round(float(np.percentile(t, 50)), 3),
        "tick_p99_ms": round(float(np.percentile(t, 99)), 3), "tick_max_ms": round(float(t.max()), 3),
        "tick_cpu_p99_ms": round(float(np.percentile(cpu, 99)), 3), "tick_cpu_max_ms": round(float(cpu.max()), 3),
        "worst_tick_cpu_ms": round(float(cpu[worst]), 3), "worst_tick_frames": int(n[worst]),
        "ticks_over_4ms": int((t > 4).sum()), "ticks_over_16ms": int((t > 16).sum()),
        "frames_received": int(frames_in), "frames_recorded": int(take.n_frames),
        "late_p99_ms": round(float(np.percentile(late, 99)), 3), "late_max_ms": round(float(late.max()), 3),
        "gc_collections": [sum(1 for _, g in gc_pauses.pauses if g == k) for k in range(3)],
        "gc_pause_max_ms": round(max((ms for ms, _ in gc_pauses.pauses), default=0.0), 3),
        "gc_full_pause_max_ms": round(max((ms for ms, g in gc_pauses.pauses if g == 2), default=0.0), 3),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000, help="decoded frames to apply (per pass)")
    parser.add_argument("--stall-s", type=float, default=60.0, help="seconds of recording for the stall figure "
                        "(0: skip it)")
    parser.add_argument("--load", type=int, default=2, help="CPU-bound processes run beside the stall figure")
    parser.add_argument("--no-gc-freeze", action="store_true", help="baseline: the session without gc.freeze")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args(argv)

    live.GC_FREEZE = not args.no_gc_freeze
    result = apply_bench(args.frames)
    stall = stall_bench(args.stall_s, args.load) if args.stall_s > 0 else None
    if args.json:
        print(json.dumps({"apply": result, "stall": stall}, indent=2))
        return 0
    print(f"Blender {result['blender']}, {N_BONES} devices on {N_BONES} bones, {args.frames} frames, µs per frame")
    print(f"{'':<34}{'apply':>10}{'+ view_layer.update':>22}")
    print(f"{'ours (feed + RigPoser.write)':<34}{result['ours_us']:>10.1f}{result['ours_with_update_us']:>22.1f}")
    print(f"{'  of which core Poser.pose_frame':<34}{result['core_pose_us']:>10.1f}")
    print(f"{'  of which add-on pose write':<34}{result['addon_write_us']:>10.1f}")
    print(f"{'core stance.pose on one frame':<34}{result['core_batch_pose_one_frame_us']:>10.1f}")
    print(f"{'raw: set 20 pose bones':<34}{result['raw_set_us']:>10.1f}{result['raw_set_with_update_us']:>22.1f}")
    print(f"ours / raw (with update): {result['ours_with_update_us'] / result['raw_set_with_update_us']:.2f}×; "
          f"goal ours ≤ 100 µs: {'met' if result['ours_us'] <= 100 else 'NOT met'}")
    if stall is None:
        return 0
    s = stall
    print(f"\nlive session, {s['devices']} clip-driven devices, {s['seconds']:g} s recording, {s['load']} CPU "
          f"burners on {s['cpus']} cores (load {s['loadavg_1min']}); ms on the main thread, and / 16.7 ms frame")
    for name in ("connect", "calibrate", "record", "stop", "disconnect"):
        ms = s[f"{name}_block_ms"]
        print(f"  {name:<12} block {ms:8.2f} ms  {ms / FRAME_PERIOD_MS:6.3f} frames")
    print(f"  calibration: the callback that calibrates {s['calibrating_tick_last_ms']:.2f} ms; slowest callback "
          f"of the window {s['calibrating_tick_max_ms']:.2f} ms")
    print(f"  connect until streaming {s['connect_until_streaming_ms']:.0f} ms (what Connect blocked before): "
          f"{s['connect_until_streaming_ms'] / max(s['connect_block_ms'], 1e-3):.0f}× the block now")
    for k in ("p50", "p99", "max"):
        ms = s[f"tick_{k}_ms"]
        print(f"  timer callback {k:<4} {ms:7.3f} ms  {ms / FRAME_PERIOD_MS:6.3f} frames")
    print(f"  main thread's own CPU per callback: p99 {s['tick_cpu_p99_ms']:.3f} ms, max {s['tick_cpu_max_ms']:.3f} "
          f"ms; the slowest callback (wall) used {s['worst_tick_cpu_ms']:.3f} ms CPU for {s['worst_tick_frames']} "
          f"frames; callbacks over 4 ms {s['ticks_over_4ms']}, over 16 ms {s['ticks_over_16ms']}")
    print(f"  callback late (after the interval it asked for): p99 {s['late_p99_ms']:.3f} ms, max "
          f"{s['late_max_ms']:.3f} ms (the main thread kept from running: GIL or CPU)")
    print(f"  garbage collections (gen 0/1/2) {'/'.join(map(str, s['gc_collections']))}, longest pause "
          f"{s['gc_pause_max_ms']:.3f} ms (full: {s['gc_full_pause_max_ms']:.3f} ms)")
    ok = s["tick_p99_ms"] <= 4 and s["tick_max_ms"] <= 16 and s["connect_block_ms"] <= 50
    print(f"  {s['ticks']} callbacks; frames received {s['frames_received']}, in the take {s['frames_recorded']}; "
          f"goal (p99 ≤ 4 ms, max ≤ 16 ms, Connect ≤ 50 ms): {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
