"""Heading drift over a long session: gyro bias random walk and a ferrous disturbance, no manual reset (issue 10).

A generated dance (``orient2_core.sim.gait``: side steps and half turns, arms waving, on the CMU skeleton) lasts
``--minutes`` (default 10); the 15 devices of the suggested layout wear it with random mounting rotations. Each
device's sensors are synthesised from its segment's motion (``motion.MotionTrack.from_animation``) on its own
datasheet errors, factory-calibrated, with an in-run gyro bias random walk (``Gyroscope.with_bias_drift``,
``--walk`` °/s/√s, default 0.02: the bias wanders ~0.5 °/s in 10 minutes) and, from minute 5 for 30 s, a steel
object 0.6 m from the subject (``sensors.TimedDisturbance`` around a ``motion.MagneticDipole`` of 20 A·m², ~15 µT
at the subject: a third of the Earth's field). The device filter (``estimate_orientation``, our defaults) runs
over the raw samples offline — the radio and host add nothing to heading drift — and the heading error against
the true orientation (BROAD's definition: the error rotation's part about the vertical) is reported per
segment: worst after the first 10 s, worst in the minute after the disturbance starts, and the mean; baseline:
the gyros alone (no correction at all) in the same run. Goal: every segment within 5° of the truth throughout.

Beside the device filter's figures, the same estimates after the body-model correction of issue 10
(:class:`orient2_core.body.align.StayAligned`, "stay aligned": the knees' hinge constraint): the take is
calibrated as a capture is, from the first 0.5 s of the dance (it starts standing in its first frame), and the
corrected device orientations are judged the same way.

    .venv/bin/python bench/drift.py [--minutes 10] [--walk 0.02] [--rate 128] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orient2_core.body.align import StayAligned
from orient2_core.body.mapping import suggest_mapping
from orient2_core.body.stance import calibrate, stance_pose
from orient2_core.device.filter import FilterParams, estimate_orientation
from orient2_core.device.motion import MagneticDipole, MotionTrack
from orient2_core.device.sensors import SensorBoard, TimedDisturbance
from orient2_core.formats.bvh import read_bvh
from orient2_core.model import quat
from orient2_core.sim.gait import locomotion

SKELETON = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"
GOAL_DEG = 5.0
DISTURB_AT_S, DISTURB_S = 300.0, 30.0
STANCE_S = (0.1, 0.6)  # the calibration window: the dance's first frame held (its start standing)
METHODS = ("ours", "ours + stay aligned", "gyro only")


def run(minutes: float, walk_dps: float, rate_hz: float, seed: int = 0) -> dict:
    skeleton = read_bvh(SKELETON).skeleton
    anim = locomotion(skeleton, "dance", seconds=minutes * 60.0)
    mapping = suggest_mapping(skeleton)
    rng = np.random.default_rng(seed)
    start = min(DISTURB_AT_S, 0.5 * minutes * 60.0)
    steel = TimedDisturbance(MagneticDipole((0.6, 0.0, -1.0), (20.0, 0.0, 0.0)), start, start + DISTURB_S)
    t = np.arange(0.0, anim.duration_s, 1.0 / rate_hz)
    est = {name: [] for name in ("ours", "gyro only")}
    truth = []
    for k, (_device, joint) in enumerate(mapping.joints.items()):
        mount = quat.normalize(rng.normal(size=4))
        track = MotionTrack.from_animation(anim, joint, mount=mount, disturbances=(steel,))
        sig = track.evaluate(t)
        board = SensorBoard.create(seed * 100 + k, 1200, 6.0)
        board.gyro.with_bias_drift(np.radians(walk_dps), seed=seed * 100 + k)
        g, a, m = board.sample(sig.gyr_rad_s, sig.acc_m_s2, sig.mag_ut, rate_hz, since_power_on_s=t + 1.0)
        cal = board.true_calibration()
        g, a, m = cal.gyro.to_units(g), cal.accel.to_units(a), cal.mag.to_units(m)
        est["ours"].append(estimate_orientation(g, a, m, rate_hz, FilterParams()))
        est["gyro only"].append(estimate_orientation(g, a, m, rate_hz, FilterParams.paper(gain_k=0.0)))
        truth.append(sig.q)
    q_true = np.stack(truth, axis=1)
    q = {name: np.stack(v, axis=1) for name, v in est.items()}  # (N, D, 4), mapping order
    window = slice(*(round(x * rate_hz) for x in STANCE_S))
    stance_cal = calibrate(skeleton, mapping, q["ours"][window], stance=stance_pose(skeleton, anim, 0))
    t1 = time.perf_counter()
    q["ours + stay aligned"], corrections = StayAligned(skeleton, stance_cal).correct(q["ours"], rate_hz)
    align_s = time.perf_counter() - t1
    settled = t >= 10.0
    window_s = (t >= start) & (t < start + 60.0)
    rows = []
    for k, (device, joint) in enumerate(mapping.joints.items()):
        row = {"device": device, "joint": joint, "role": mapping.roles.get(device, ""),
               "correction_max_deg": round(float(np.degrees(np.abs(corrections[:, k]).max())), 2)}
        for name in METHODS:
            head = np.degrees(quat.error_angles(q[name][:, k], q_true[:, k])[1])
            row[name] = {"max_deg": round(float(head[settled].max()), 2),
                         "disturbance_max_deg": round(float(head[window_s].max()), 2),
                         "mean_deg": round(float(head[settled].mean()), 2)}
        rows.append(row)
    return {"minutes": minutes, "walk_dps_per_sqrt_s": walk_dps, "rate_hz": rate_hz, "disturbance_s": [start,
            start + DISTURB_S], "segments": rows, "align_s": round(align_s, 2),
            "goal_met": {name: all(r[name]["max_deg"] <= GOAL_DEG for r in rows) for name in METHODS}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--walk", type=float, default=0.02, help="gyro bias random walk, deg/s per sqrt(s)")
    ap.add_argument("--rate", type=float, default=128.0, help="sample rate, Hz (default 128)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    report = run(args.minutes, args.walk, args.rate)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    if args.json:
        print(json.dumps(report))
    else:
        lo, hi = report["disturbance_s"]
        print(f"heading error over {args.minutes:g} min, gyro bias walk {args.walk:g} deg/s/sqrt(s), steel object "
              f"{lo:.0f}-{hi:.0f} s ({report['wall_s']:.0f} s wall; stay aligned {report['align_s']:.1f} s)")
        print("per method: max after 10 s / max in the minute from the disturbance / mean (deg)")
        print(f"{'segment':<16} " + " ".join(f"{name:>22}" for name in METHODS) + f" {'ours/aligned':>12}")
        for r in report["segments"]:
            cells = [f"{r[n]['max_deg']:6.2f} {r[n]['disturbance_max_deg']:6.2f} {r[n]['mean_deg']:6.2f}"
                     for n in METHODS]
            o, s = r["ours"]["max_deg"], r["ours + stay aligned"]["max_deg"]
            ratio = o / s if s > 0 else float("inf")
            print(f"{r['role'] or r['joint']:<16} " + " ".join(f"{c:>22}" for c in cells) + f" {ratio:11.2f}x")
        for name in METHODS:
            met = report["goal_met"][name]
            print(f"goal: every segment within {GOAL_DEG:g} deg throughout, {name}: {'met' if met else 'NOT met'}")
    return 0 if report["goal_met"]["ours + stay aligned"] else 1


if __name__ == "__main__":
    sys.exit(main())
