"""Long takes: memory while recording and time to bake, for an N-minute take of 15 devices at 64 Hz.

The frames are ``network.Frame`` objects as the host API hands them out (slowly turning orientations, 1 % of the
samples missing), generated as fast as the recorder takes them and fed to the capture engine (``capture.Capture``:
a 1 s stance window, then the journal's writer thread and ``take.TakeWriter``) — the same path as
``orient2 record``, minus the serial link. Reported: peak RSS of the process while recording (VmHWM), its growth
over the last 90 % of the take (flat memory ⇒ ~0), the baseline of a recorder that kept the frames in memory (the
take's data size, float64 as the host API delivers it), the journal size, the recording's wall and CPU time (every
thread: the caller's and the journal's), and the time ``bake.bake_file`` needs for the take → BVH at the take's
rate.

    .venv/bin/python bench/long_take.py [--minutes 60] [--out PATH] [--json]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orient2_core.body.bake import bake_file
from orient2_core.body.mapping import suggest_mapping
from orient2_core.body.take import SUFFIX
from orient2_core.formats.bvh import read_bvh
from orient2_core.host.capture import Capture
from orient2_core.host.network import Frame
from orient2_core.model import quat

CLIP = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"
RATE_HZ = 64.0


def _rss_mb() -> float:
    """Peak RSS of this process so far: VmHWM (Linux; ``ru_maxrss`` would carry a forking parent's peak across
    exec), else ``ru_maxrss``."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def record(path: Path, minutes: float) -> dict:
    skeleton = read_bvh(CLIP).skeleton
    mapping = suggest_mapping(skeleton)
    devices = tuple(sorted(mapping.device_ids))
    d = len(devices)
    n = round(minutes * 60 * RATE_HZ)
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(d, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    q0 = quat.from_rotvec(rng.normal(size=(d, 3)))
    block = 640  # frames generated per numpy batch (10 s)
    t0, cpu0 = time.perf_counter(), time.process_time()
    rss_early = None
    capture = Capture(devices, RATE_HZ, skeleton=skeleton, mapping=mapping)
    capture.begin_stance(1.0 - 0.5 / RATE_HZ)  # the first 64 frames; the capture starts at 1 s
    capture.start_recording(path, overwrite=True)
    journal = capture.journal
    for start in range(0, n, block):
        k = np.arange(start, min(n, start + block))
        t = k / RATE_HZ
        q = quat.multiply(quat.from_rotvec(np.sin(0.3 * t)[:, None, None] * axes[None]), q0[None])
        lost = rng.random((k.size, d)) < 0.01
        q[lost] = np.nan
        ts = np.where(lost, np.nan, t[:, None] + 5e-4)
        for i, number in enumerate(k):
            missing = tuple(a for a, x in zip(devices, lost[i], strict=True) if x)
            capture.feed([Frame(int(number), 1000.0 + t[i], float(t[i]), devices, ts[i], q[i], missing)])
        if rss_early is None and start + block >= n // 10:
            rss_early = _rss_mb()
    capture.close()
    journal.wait()
    record_s, record_cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
    rss = _rss_mb()
    return {"minutes": minutes, "frames": n, "capture_frames": n - round(RATE_HZ), "devices": d,
            "record_s": round(record_s, 2), "record_cpu_s": round(record_cpu_s, 2),
            "peak_rss_recording_mb": round(rss, 1), "rss_growth_mb": round(rss - (rss_early or rss), 1),
            "in_memory_baseline_mb": round(n * d * (4 + 1 + 1) * 8 / 2**20, 1),
            "journal_mb": round(path.stat().st_size / 2**20, 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--out", type=Path, help="take path (default: a temporary file)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="orient2-long-") as tmp:
        path = args.out or Path(tmp) / f"long{SUFFIX}"
        r = record(path, args.minutes)
        t0 = time.perf_counter()
        result, _ = bake_file(path, path.with_suffix(".bvh"), fps=RATE_HZ)
        r["bake_s"] = round(time.perf_counter() - t0, 2)
        r["baked_frames"] = result.animation.n_frames
        r["bvh_mb"] = round(path.with_suffix(".bvh").stat().st_size / 2**20, 1)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"{r['minutes']:g}-minute take, {r['devices']} devices at {RATE_HZ:g} Hz: {r['frames']} frames")
        ratio = r["in_memory_baseline_mb"] / r["peak_rss_recording_mb"]
        print(f"  recording  {r['record_s']:.1f} s ({r['record_cpu_s']:.1f} s CPU, every thread); peak RSS "
              f"{r['peak_rss_recording_mb']:.0f} MB (goal < 200), growth over the last 90 % {r['rss_growth_mb']:.1f} "
              f"MB; a recorder keeping the frames would hold {r['in_memory_baseline_mb']:.0f} MB more ({ratio:.1f}x "
              f"our peak); journal {r['journal_mb']:.0f} MB")
        print(f"  bake → BVH {r['bake_s']:.1f} s (goal < 60) for {r['baked_frames']} frames, {r['bvh_mb']:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
