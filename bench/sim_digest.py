"""A digest of one simulated take, to check that a change to the simulator (speed work) leaves its results equal to
the bit: run it in two trees (e.g. ``git archive main`` unpacked beside the branch) and compare the printed digests.

Digested: every frame of the take (frame number, frame time, each sample's time, int16 quaternion and missing
flag), the marks, and every device's calibration and raw counts (time, gyro, accelerometer, magnetometer) up to the
clip's end, from ``simulate_take`` (15 devices on the suggested layout, ``--loss``, ``--seed``). Host-side wall
times (``host_time_s``) and what follows the host's stop (which depends on the wall-clock moment the stop lands)
are left out.

    .venv/bin/python bench/sim_digest.py [--clip examples/data/cmu_02_01.bvh] [--loss 0.01] [--seed 0]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orient2_core.body.take import read_take
from orient2_core.model.calibration import encode_calibration
from orient2_core.sim.simulation import simulate_take

CLIP = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"


def digest(clip: Path, loss: float, seed: int) -> tuple[str, int, float]:
    """(hex digest, frames, seconds simulated)."""
    with tempfile.TemporaryDirectory(prefix="orient2-digest-") as tmp:
        out = Path(tmp) / "take.o2take"
        cap = simulate_take(clip, out, loss=loss, seed=seed, raw=True)
        take = read_take(out)
    end = cap.clip_start_s + cap.clip.duration_s
    h = hashlib.sha256()
    for name in ("frame_numbers", "frame_time_s", "sample_time_s", "quats_raw", "missing"):
        h.update(name.encode())
        h.update(np.ascontiguousarray(getattr(take, name)).tobytes())
    h.update(repr(sorted(take.marks.items())).encode())
    for d in cap.devices:  # SimulatedDevice, or (older trees) the firmware Device itself
        raw = d.raw if hasattr(d, "raw") else d.raw_samples()
        keep = raw.t_s <= end
        h.update(encode_calibration(d.calibration))
        for name in ("t_s", "gyro", "accel", "mag"):
            h.update(np.ascontiguousarray(getattr(raw, name)[keep]).tobytes())
    return h.hexdigest(), take.n_frames, end


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", type=Path, default=CLIP)
    ap.add_argument("--loss", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    hexdigest, frames, simulated_s = digest(args.clip, args.loss, args.seed)
    print(f"{args.clip.name}, 15 devices, loss {args.loss:g}, seed {args.seed}: {frames} frames, "
          f"{simulated_s:.2f} simulated s in {time.perf_counter() - t0:.1f} s; digest {hexdigest[:32]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
