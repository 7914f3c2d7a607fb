"""Where the device filter's error on the e2e clips comes from: per segment, inclination vs heading, and how much of
it is the lean that the body's own accelerations leave in the filter's low-passed accelerometer.

Per clip (the e2e bench's: the generated locomotion clips and the shared CMU clips), the 15 devices of the suggested
layout wear it exactly as ``sim.simulation.simulate_take`` makes them (``link.basestation.subject_devices``: mid-
segment, random mounting, datasheet sensor errors, factory calibration, 1200 °/s / 6 g), the firmware samples at
256 Hz and its filter (``FilterParams`` as the firmware configures it) runs over the raw samples offline; each
estimate is compared with the device's true orientation on the clip's part (no radio, host or body model: the
e2e bench's rotation error is within 0.1° of this). Columns:

- **filter**: mean angle (°) over devices and samples; **incl.**: its inclination part (the angle between true and
  estimated vertical);
- **lean**: mean of the lean predicted from the device's true specific force in the world, low-passed by the
  filter's own 2nd-order Butterworth (τ = ``tau_acc_s``), and its correlation **r** with the inclination error;
- **− lean (hips)**: the filter's error once the lean predicted from the *hips* device's true acceleration is
  taken off every segment (what a path-based removal, ``body.tilt``, can reach at best);
- **τ 6 s / τ 10 s**: the filter with a longer accelerometer time constant; **VQF**: VQF 2.1 (9D, its defaults)
  on the same samples. ``--broad`` adds the same time constants on BROAD (bench/filter_accuracy.py's metric);
- below, the filter on the **plausible** samples (the e2e bench's: 2 s from a source glitch), and on those of them
  at least ``recover_s`` after the device's gyro was last railed (**settled**): what saturations leave.

``--segments CLIP`` prints one clip per segment (error, inclination, peak true rate, |a| p99, share of railed gyro
and accelerometer samples).

    .venv/bin/python bench/accel_tilt.py [--clips DIR] [--segments gen_run] [--broad] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import vqf

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from e2e_fidelity import plausible_samples  # bench/, beside this script

from orient2_core.body.mapping import suggest_mapping
from orient2_core.device.filter import FilterParams, estimate_orientation
from orient2_core.device.firmware import filter_params
from orient2_core.device.sensors import GYRO_STARTUP_S
from orient2_core.formats.bvh import read_bvh
from orient2_core.link.basestation import subject_devices
from orient2_core.model import quat
from orient2_core.model.frames import ENU_FROM_NED
from orient2_core.model.numerics import butter_lowpass_sos, sosfilt_from_rest
from orient2_core.sim.gait import CLIPS, locomotion
from orient2_core.sim.simulation import held_clip

SKELETON = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"
DEFAULT_CLIPS = Path(__file__).resolve().parents[2] / "shared" / "data" / "bvh"
#: as simulate_take: lead-in and stance before the clip plays
HOLD_S = 0.6 + 2.0
TAUS_S = (6.0, 10.0)
G = 9.81
RAILED = 0.97


def devices(anim, mapping, seed: int = 0) -> tuple[float, list[dict]]:
    """The clip's start (device clock) and per device: role, its column in ``mapping``, times, calibrated samples,
    truth, filter params."""
    start = round(HOLD_S * anim.rate_hz) / anim.rate_hz
    out = []
    for d in subject_devices(held_clip(anim, start), mapping.joints, seed=seed, raw=True):
        d.advance_to(start + anim.duration_s)
        raw, cal = d.raw_samples(), d.calibration
        ok = raw.t_s >= GYRO_STARTUP_S + 1.0 / raw.rate_hz  # as the firmware: no sample from the gyros' turn-on
        truth = d.motion.evaluate(raw.t_s[ok])
        out.append({"role": mapping.joints[d.device_id], "col": list(mapping.device_ids).index(d.device_id),
                    "t": raw.t_s[ok], "rate": raw.rate_hz,
                    "g": cal.gyro.to_units(raw.gyro[ok]), "a": cal.accel.to_units(raw.accel[ok]),
                    "m": cal.mag.to_units(raw.mag[ok]), "truth": truth, "params": filter_params(d.config),
                    "gyro_fs": d.sensors.gyro.full_scale, "accel_fs": d.sensors.accel.full_scale})
    return start, out


def inclination_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Angle (°) between the true vertical and the estimated one (NED: +Z down), seen in the sensor frame."""
    down = np.array([0.0, 0.0, 1.0])
    a = quat.rotate(quat.conjugate(q_est), down)
    b = quat.rotate(quat.conjugate(q_true), down)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def lean(force_world: np.ndarray, rate_hz: float, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The lean (°) and its rotation (world frame, estimate = E ⊗ truth) that the filter's low-pass of the world
    specific force ``force_world`` (NED) leaves: LP(f) read as up."""
    sos = butter_lowpass_sos(2, np.sqrt(2.0) / (2.0 * np.pi * tau_s), rate_hz)
    tilt = quat.arc(sosfilt_from_rest(sos, force_world), [0.0, 0.0, -1.0])
    return np.degrees(quat.angle_between(tilt, quat.identity())), tilt


def since_railed_s(d: dict) -> np.ndarray:
    """Seconds since the device's gyro was last railed (inf before the first time)."""
    t = d["t"]
    railed = t[(np.abs(d["g"]) >= RAILED * d["gyro_fs"]).any(axis=1)]
    if railed.size == 0:
        return np.full(t.size, np.inf)
    i = np.searchsorted(railed, t, side="right") - 1
    return np.where(i >= 0, t - railed[np.maximum(i, 0)], np.inf)


def run_clip(anim, name: str, seed: int) -> tuple[dict, list[dict]]:
    mapping = suggest_mapping(anim.skeleton)
    start, devs = devices(anim, mapping, seed)
    keep, _ = plausible_samples(anim, mapping)
    recover_s = FilterParams().recover_s
    hips = devs[0]["truth"]
    _, hips_lean = lean(quat.rotate(hips.q, hips.acc_m_s2), devs[0]["rate"], FilterParams().tau_acc_s)
    acc = {k: [] for k in ("filter", "incl", "lean", "minus_lean", "vqf", *(f"tau{t:g}" for t in TAUS_S),
                           "plausible", "settled")}
    segments = []
    for d in devs:
        s, tr = d["t"] >= start, d["truth"]
        q = estimate_orientation(d["g"], d["a"], d["m"], d["rate"], d["params"])
        err = np.degrees(quat.angle_between(q, tr.q))
        incl = inclination_deg(q, tr.q)
        lean_deg, _ = lean(quat.rotate(tr.q, tr.acc_m_s2), d["rate"], d["params"].tau_acc_s)
        n = min(len(q), len(hips_lean))
        straight = np.degrees(quat.angle_between(quat.multiply(quat.conjugate(hips_lean[:n]), q[:n]), tr.q[:n]))
        acc["filter"].append(err[s])
        frame = np.clip(np.round((d["t"] - start) * anim.rate_hz).astype(int), 0, anim.n_frames - 1)
        plausible = s & keep[frame, d["col"]]
        acc["plausible"].append(err[plausible])
        acc["settled"].append(err[plausible & (since_railed_s(d) >= recover_s)])
        acc["incl"].append(incl[s])
        acc["lean"].append(lean_deg[s])
        acc["minus_lean"].append(straight[s[:n]])
        for tau in TAUS_S:
            qt = estimate_orientation(d["g"], d["a"], d["m"], d["rate"], d["params"].replace(tau_acc_s=tau))
            acc[f"tau{tau:g}"].append(np.degrees(quat.angle_between(qt, tr.q))[s])
        qv = vqf.VQF(1.0 / d["rate"]).updateBatch(*(np.ascontiguousarray(d[k]) for k in "gam"))["quat9D"]
        acc["vqf"].append(np.degrees(quat.angle_between(qv, quat.multiply(ENU_FROM_NED, tr.q)))[s])  # VQF: ENU
        an = np.linalg.norm(d["a"][s], axis=1) / G
        segments.append({"segment": d["role"], "filter_deg": round(float(err[s].mean()), 2),
                         "incl_deg": round(float(incl[s].mean()), 2),
                         "peak_dps": round(float(np.degrees(np.abs(tr.gyr_rad_s[s]).max()))),
                         "acc_p99_g": round(float(np.percentile(an, 99)), 2),
                         "gyro_railed": round(float((np.abs(d["g"][s]) >= RAILED * d["gyro_fs"]).any(1).mean()), 4),
                         "accel_railed": round(float((np.abs(d["a"][s]) >= RAILED * d["accel_fs"]).any(1).mean()),
                                               4)})
    pooled = {k: np.concatenate(v) for k, v in acc.items()}
    row = {"clip": name, **{k: round(float(v.mean()), 2) for k, v in pooled.items()},
           "filter_p95": round(float(np.percentile(pooled["filter"], 95)), 2),
           "r_lean_incl": round(float(np.corrcoef(pooled["lean"], pooled["incl"])[0, 1]), 3),
           "plausible_p95": round(float(np.percentile(pooled["plausible"], 95)), 2),
           "settled_p95": round(float(np.percentile(pooled["settled"], 95)), 2),
           "settled_share": round(pooled["settled"].size / pooled["plausible"].size, 3)}
    return row, segments


def broad_taus() -> dict[str, dict[str, float]]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from filter_accuracy import BROAD, broad_rmse_deg, group_means, load_trials, run_ours

    if not (BROAD / "trials.json").exists():
        return {}
    trials = load_trials(None)
    out = {}
    for tau in (FilterParams().tau_acc_s, *TAUS_S):
        fn = run_ours(FilterParams(tau_acc_s=tau))
        groups = group_means({t.name: broad_rmse_deg(fn(t), t) for t in trials}, trials)
        out[f"tau {tau:g} s"] = {g: round(groups[g]["total"], 2) for g in ("undisturbed", "disturbed")}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=Path, default=DEFAULT_CLIPS, help="folder of BVH clips (with the generated ones)")
    ap.add_argument("--segments", default="gen_run", help="the clip to print per segment (default gen_run)")
    ap.add_argument("--broad", action="store_true", help="also the longer time constants on BROAD")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    skeleton = read_bvh(SKELETON).skeleton
    clips = [(f"gen_{k}", locomotion(skeleton, k)) for k in CLIPS]
    clips += [(p.stem, read_bvh(p)) for p in sorted(args.clips.glob("*.bvh"))]
    rows, per_segment = [], {}
    for name, anim in clips:
        print(f"{name} ...", file=sys.stderr, flush=True)
        row, segments = run_clip(anim, name, args.seed)
        rows.append(row)
        if name == args.segments:
            per_segment = {"clip": name, "segments": segments}
    broad = broad_taus() if args.broad else {}
    if args.json:
        print(json.dumps({"clips": rows, "per_segment": per_segment, "broad": broad}))
        return 0
    print("\nsensor level: every device's filter output against its true orientation on the clip (deg, mean)")
    head = ["filter", "p95", "incl.", "lean", "r", "- lean (hips)", *(f"tau {t:g} s" for t in TAUS_S), "VQF"]
    print(f"{'clip':<16}" + "".join(f"{h:>14}" for h in head))
    for r in rows:
        vals = [r["filter"], r["filter_p95"], r["incl"], r["lean"], r["r_lean_incl"], r["minus_lean"],
                *(r[f"tau{t:g}"] for t in TAUS_S), r["vqf"]]
        print(f"{r['clip']:<16}" + "".join(f"{v:>14.2f}" if k != 4 else f"{v:>14.3f}" for k, v in enumerate(vals)))
    print("\nplausible samples (as bench/e2e_fidelity.py), and of those the ones a recovery period (recover_s) or "
          "more after the device's gyro was last railed: mean / p95 (deg), share kept")
    for r in rows:
        print(f"{r['clip']:<16} plausible {r['plausible']:6.2f} / {r['plausible_p95']:6.2f}   settled "
              f"{r['settled']:6.2f} / {r['settled_p95']:6.2f} ({r['settled_share']:.1%})")
    if per_segment:
        print(f"\n{per_segment['clip']} per segment:")
        keys = ("filter_deg", "incl_deg", "peak_dps", "acc_p99_g", "gyro_railed", "accel_railed")
        print(f"{'segment':<16}" + "".join(f"{k:>14}" for k in keys))
        for s in per_segment["segments"]:
            print(f"{s['segment']:<16}" + "".join(f"{s[k]:>14}" for k in keys))
    if broad:
        print("\nBROAD mean total RMSE (deg), ours with the accelerometer time constant changed:")
        for name, g in broad.items():
            print(f"  {name}: undisturbed {g['undisturbed']:.2f}, disturbed {g['disturbed']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
