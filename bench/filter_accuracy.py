"""BROAD accuracy and throughput of the device filter against VQF and x-io Fusion, with the ablation of our parts.

    .venv/bin/python bench/filter_accuracy.py [--trials NAME_OR_GLOB ...] [--json]

Runs on the BROAD recordings in ../shared/data/broad (exits with a message if absent). For every selected trial it
runs our filter (default), the paper's plain filter, our filter with each improvement switched off, VQF (``vqf``,
the online 9D filter) and x-io Fusion (``imufusion``, ENU convention). Our NED output is rotated to ENU first.
Metric (BROAD): q_err = q_est ⊗ q_opt⁻¹; total = 2·acos|w|, heading = 2·atan|z/w|, inclination = 2·acos√(w²+z²);
RMSE in degrees over the ``movement`` samples (with a valid reference) per trial, then the plain mean per group.
Throughput: samples/s of our batch filter against VQF's C++ core (``VQF.updateBatch``) on the same data, and the
cost of one 256 Hz device on the per-sample step path as a fraction of real time.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import imufusion
import numpy as np
import scipy.io
import vqf

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orient2_core.device.filter import FilterParams, OrientationFilter, estimate_orientation  # noqa: E402
from orient2_core.model import quat  # noqa: E402
from orient2_core.model.frames import ENU_FROM_NED  # noqa: E402

BROAD = REPO.parent / "shared" / "data" / "broad"
#: the improvements of FilterParams that switch off, for the ablation
FEATURES = ("decouple", "acc_lpf", "bias_est", "rest", "mag_gate", "adaptive", "mag_dip_acc", "mag_innov", "recover")
GOALS = {"undisturbed": 1.25, "disturbed": 1.5}
THROUGHPUT_GOAL = 0.5
DEVICE_RATE_HZ = 256.0


@dataclasses.dataclass
class Trial:
    name: str
    groups: list[str]
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    q_ref: np.ndarray
    use: np.ndarray
    rate_hz: float


def load_trials(patterns: list[str] | None) -> list[Trial]:
    meta = json.loads((BROAD / "trials.json").read_text())["trials"]
    files = sorted(BROAD.glob("*.mat"))
    if patterns:
        files = [f for f in files if any(fnmatch.fnmatch(f.stem, p) or f.stem.startswith(p) for p in patterns)]
    trials = []
    for f in files:
        d = scipy.io.loadmat(f, squeeze_me=True)
        q_ref = np.asarray(d["opt_quat"], dtype=np.float64)
        use = np.asarray(d["movement"], dtype=bool) & np.all(np.isfinite(q_ref), axis=1)
        gyr, acc, mag = (np.ascontiguousarray(d[k], dtype=np.float64) for k in ("imu_gyr", "imu_acc", "imu_mag"))
        trials.append(Trial(f.stem, meta.get(f.stem, {}).get("groups", ["all_trials"]), gyr, acc, mag, q_ref, use,
                            float(d["sampling_rate"])))
    return trials


def broad_rmse_deg(q_est_enu: np.ndarray, t: Trial) -> dict[str, float]:
    """BROAD's total / heading / inclination RMSE (degrees) over the trial's movement samples."""
    errors = dict(zip(("total", "heading", "inclination"), quat.error_angles(q_est_enu[t.use], t.q_ref[t.use]),
                      strict=True))
    return {k: float(np.degrees(np.sqrt(np.mean(v**2)))) for k, v in errors.items()}


def run_ours(params: FilterParams) -> Callable[[Trial], np.ndarray]:
    def run(t: Trial) -> np.ndarray:
        return quat.multiply(ENU_FROM_NED, estimate_orientation(t.gyr, t.acc, t.mag, t.rate_hz, params))
    return run


def run_vqf(t: Trial) -> np.ndarray:
    return vqf.VQF(1.0 / t.rate_hz).updateBatch(t.gyr, t.acc, t.mag)["quat9D"]


def run_fusion(t: Trial) -> np.ndarray:
    """x-io Fusion with its documented example settings (ENU, gain 0.5, 10° rejections, 5 s timeout) + bias."""
    settings = imufusion.AhrsSettings(sample_rate=t.rate_hz, gain=0.5, gyroscope_range=2000.0,
                                      acceleration_rejection=10.0, magnetic_rejection=10.0, rejection_timeout=5.0)
    # imufusion 1.3.3's constructor ignores ``convention`` (it stays NWU): set the property and check it took
    settings.convention = imufusion.CONVENTION_ENU
    if settings.convention != imufusion.CONVENTION_ENU:
        raise RuntimeError("imufusion did not accept the ENU convention")
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(settings)
    bias = imufusion.Bias()
    bias.set_settings(imufusion.BiasSettings(sample_rate=t.rate_hz))
    gyr_dps = np.degrees(t.gyr)
    acc_g = t.acc / 9.81
    out = np.empty((t.gyr.shape[0], 4))
    for i in range(out.shape[0]):
        ahrs.update(bias.update(gyr_dps[i]), acc_g[i], t.mag[i])
        out[i] = ahrs.get_quaternion()
    return out


def methods() -> dict[str, Callable[[Trial], np.ndarray]]:
    ours = FilterParams()
    table: dict[str, Callable[[Trial], np.ndarray]] = {"ours": run_ours(ours), "paper": run_ours(FilterParams.paper())}
    for feature in FEATURES:
        table[f"ours-{feature}"] = run_ours(ours.replace(**{feature: False}))
    # motion-phase bias estimation shows where there is no rest phase to learn the bias from
    table["ours-rest-bias_est"] = run_ours(ours.replace(rest=False, bias_est=False))
    table["vqf"] = run_vqf
    table["fusion"] = run_fusion
    return table


def group_means(per_trial: dict[str, dict[str, float]], trials: list[Trial]) -> dict[str, dict[str, float]]:
    order = [g["name"] for g in json.loads((BROAD / "trials.json").read_text())["groups"]]
    out = {}
    for group in order:
        members = [t.name for t in trials if group in t.groups]
        if members:
            out[group] = {k: float(np.mean([per_trial[n][k] for n in members])) for k in ("total", "heading",
                                                                                         "inclination")}
            out[group]["n"] = len(members)
    return out


def best_time_s(fn: Callable[[], object], repeats: int = 3) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def throughput(trials: list[Trial]) -> dict[str, float]:
    t = max(trials, key=lambda x: x.gyr.shape[0])
    n = t.gyr.shape[0]
    run_ours(FilterParams())(t)  # compile / warm up
    ours_s = best_time_s(lambda: estimate_orientation(t.gyr, t.acc, t.mag, t.rate_hz))
    vqf_s = best_time_s(lambda: run_vqf(t))
    f = OrientationFilter(DEVICE_RATE_HZ)
    steps = min(n, int(DEVICE_RATE_HZ * 20))
    f.step(t.gyr[0], t.acc[0], t.mag[0])
    t0 = time.perf_counter()
    for i in range(steps):
        f.step(t.gyr[i], t.acc[i], t.mag[i])
    step_s = (time.perf_counter() - t0) / steps
    return {"trial": t.name, "samples": n, "ours_samples_per_s": n / ours_s, "vqf_samples_per_s": n / vqf_s,
            "ratio_to_vqf": vqf_s / ours_s, "step_us": step_s * 1e6,
            "step_fraction_of_real_time_256hz": step_s * DEVICE_RATE_HZ}


def print_report(result: dict) -> None:
    groups = result["groups"]
    vqf_g = groups["vqf"]
    main = [g for g in ("undisturbed", "disturbed") if g in vqf_g]
    print("\nBROAD mean RMSE per group (degrees; total / heading / inclination), ratio = total / VQF's total")
    head = f"{'method':18s}" + "".join(f"{g:>30s}{'ratio':>7s}" for g in main)
    print(head)
    for name, gm in groups.items():
        row = f"{name:18s}"
        for g in main:
            m = gm[g]
            ratio = m["total"] / vqf_g[g]["total"]
            row += f"{m['total']:>14.2f} / {m['heading']:5.2f} / {m['inclination']:4.2f}{ratio:>7.2f}"
        print(row)
    print("\nmean total RMSE per group (degrees)")
    shown = ["ours", "paper", "vqf", "fusion"]
    print(f"{'group':20s}{'n':>3s}" + "".join(f"{s:>9s}" for s in shown))
    for g, m in vqf_g.items():
        print(f"{g:20s}{m['n']:>3d}" + "".join(f"{groups[s][g]['total']:>9.2f}" for s in shown))
    print("\ntotal RMSE per trial (degrees)")
    print(f"{'trial':46s}" + "".join(f"{s:>9s}" for s in shown))
    for trial, per in result["trials"].items():
        print(f"{trial:46s}" + "".join(f"{per[s]['total']:>9.2f}" for s in shown))
    tp = result["throughput"]
    print(f"\nthroughput on {tp['trial']} ({tp['samples']} samples): ours {tp['ours_samples_per_s']:,.0f} samples/s, "
          f"VQF C++ {tp['vqf_samples_per_s']:,.0f} samples/s, ratio {tp['ratio_to_vqf']:.2f} (goal >= "
          f"{THROUGHPUT_GOAL}); step path {tp['step_us']:.1f} µs/sample = "
          f"{100 * tp['step_fraction_of_real_time_256hz']:.2f} % of real time for one 256 Hz device")
    for goal, ok in result["goals"].items():
        print(f"goal {goal}: {'PASS' if ok else 'FAIL'}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", nargs="*", help="trial names, prefixes or globs (default: all present)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    args = ap.parse_args(argv)
    if not (BROAD / "trials.json").exists():
        print(f"BROAD data not found at {BROAD}: nothing to bench (expected ../shared/data/broad)")
        return 0
    trials = load_trials(args.trials)
    if not trials:
        print(f"no BROAD trial matches {args.trials}", file=sys.stderr)
        return 2
    table = methods()
    per_trial: dict[str, dict[str, dict[str, float]]] = {}
    for i, t in enumerate(trials, 1):
        print(f"[{i}/{len(trials)}] {t.name} ({t.gyr.shape[0]} samples)", file=sys.stderr, flush=True)
        per_trial[t.name] = {name: broad_rmse_deg(fn(t), t) for name, fn in table.items()}
    groups = {name: group_means({n: per[name] for n, per in per_trial.items()}, trials) for name in table}
    tp = throughput(trials)
    goals = {f"{g} total <= {ratio} x VQF": groups["ours"][g]["total"] <= ratio * groups["vqf"][g]["total"]
             for g, ratio in GOALS.items() if g in groups["vqf"]}
    goals[f"batch throughput >= {THROUGHPUT_GOAL} x VQF"] = tp["ratio_to_vqf"] >= THROUGHPUT_GOAL
    result = {"trials": per_trial, "groups": groups, "throughput": tp, "goals": goals}
    if args.json:
        print(json.dumps(result))
    else:
        print_report(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
