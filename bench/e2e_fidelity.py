"""End-to-end fidelity: simulate → capture → bake every clip of a folder, compared with the clip frame by frame.

Per clip: the simulated subject (``orient2_core.sim.simulation.simulate_take``: 15 devices on the suggested layout,
datasheet sensor noise, ``--loss`` radio packet loss, the emulated basestation on a pty in a process of its own, the
host through pyserial) records a take; it is baked at the clip's own rate (frames one for one) and compared with the
source. In the same run, from the very raw sensor samples the devices' firmware filtered, two baselines go through the
same stance calibration and bake:

- **gyro only**: the gyros integrated from the first sample's accelerometer/magnetometer orientation
  (``FilterParams.paper(gain_k=0)``: no correction at all afterwards);
- **accel/mag only**: each sample's TRIAD orientation (down from the accelerometer, north from the magnetometer),
  no gyro.

(Both baked with ``tilt=False``: no low-passed accelerometer leans them.) Row **ours − tilt removal**: the same take
baked with ``tilt=False``, i.e. without ``body.tilt`` taking the devices' acceleration lean off the body.

Metrics (``simulation.fidelity``): rotation = angle between baked and source world orientation of the mapped
segments (degrees, every frame and segment; mean and p95), raw and on **plausible samples** (a segment's samples
farther than 2 s from a source frame where it turns faster than 2000 °/s: optical-mocap glitches no body-worn
device can feel), with the share kept; posture = world joint positions of all joints with the source's root
position, clip units → cm by the simulator's 1.70 m subject scaling. Motion (issue 10): the hips' horizontal
path error against the source (mean and end point, cm and % of the source's path measured at 10 Hz), foot skate
(mean horizontal slide over each of the source's planted steps of the foot's sole point that moved least, first
to last frame of the step, cm per step; the source's own figure beside it), floor penetration (deepest sole
point below the stance floor, cm), torso direction error (hips→head, degrees mean), saturation recovery (time
from the last railed gyro sample of each saturation episode until that segment is back within 5°), and the
simulation's real-time ratio (simulated seconds / wall seconds, 15 devices, un-paced full chain). Goals
(issue 10), every clip, 1 % packet loss:
rotation on plausible samples mean ≤ 2°, p95 ≤ 6°; hips path mean and end ≤ 5 % of the path on clips that
travel (hips end ≥ 1.5 m from their start: walks, runs); skate ≤ 2 cm per step (on the plausible steps: the
pelvis and leg segments plausible over the whole step, when there are any; the raw figure beside it); floor ≤ 1 cm;
torso ≤ 3° mean;
and with a simulated tracker on the hips fused (``sim.tracker``: 30 Hz, 50 ms latency + ≤ 5 ms jitter, 4 mm noise,
5 % dropouts, a 0.5 s occlusion, its capture instants stamped; row "ours + reference point") hips path mean ≤ 2 cm;
row "+ reference, unstamped": the same stream without stamps, its latency estimated at bake (no goal: shown to
say what the stamps buy).

    .venv/bin/python bench/e2e_fidelity.py [--clips DIR] [--locomotion] [--loss 0.01] [--seed 0] [--json]

Without ``--clips``: the shared clips and the generated locomotion clips (``orient2_core.sim.gait``: walk, run,
turn, jump, dance on the CMU skeleton with exact ground truth: planted feet never slide); ``--locomotion`` adds
the generated ones to a ``--clips`` folder.

A clip whose skeleton has no 15-device layout is reported as skipped with the reason (exit status 1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

# the simulation is timed on one core: BLAS threads only add hand-over costs to its small matrices (set before numpy)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orient2_core.body.bake import bake, stance_calibration
from orient2_core.body.mapping import Mapping, suggest_layout
from orient2_core.body.root_motion import Soles, sole_points, sole_positions
from orient2_core.body.stance import stance_pose
from orient2_core.body.take import SUFFIX, Take, read_take
from orient2_core.device.filter import FilterParams, estimate_orientation
from orient2_core.device.motion import SUBJECT_HEIGHT_M
from orient2_core.device.sensors import GYRO_STARTUP_S
from orient2_core.errors import Orient2Error
from orient2_core.formats.bvh import read_bvh, write_bvh
from orient2_core.model import quat
from orient2_core.model.calibration import DeviceCalibration, RawBlock
from orient2_core.model.calibration_fit import triad
from orient2_core.model.skeleton import Animation
from orient2_core.sim.gait import CLIPS, locomotion
from orient2_core.sim.simulation import SimulatedCapture, fidelity, path_error, simulate_take
from orient2_core.sim.tracker import TrackerSpec

#: issue 10's goals: rotation on plausible samples; the hips' path on clips that travel; feet; floor; torso.
GOAL_MEAN_DEG, GOAL_P95_DEG = 2.0, 6.0
GOAL_PATH_FRACTION = 0.05
GOAL_SKATE_CM, GOAL_FLOOR_CM, GOAL_TORSO_DEG = 2.0, 1.0, 3.0
#: with the simulated tracker (30 Hz, 50 ms latency, 4 mm noise, 5 % dropouts and a 0.5 s occlusion) fused: cm
GOAL_REFERENCE_CM = 2.0
#: a clip "travels" (walks, runs: the path goal applies) when its hips end this far (m) from where they started.
TRAVEL_M = 1.5
#: the segments whose orientations place the feet: a planted step counts as plausible (skate goal) when all of
#: them are plausible over the whole step
LEG_ROLES = ("pelvis", "left_thigh", "left_shin", "left_foot", "right_thigh", "right_shin", "right_foot")
#: a source foot is planted while its lowest sole point is this close to the floor (m) and this slow (m/s).
PLANTED_HEIGHT_M, PLANTED_SPEED_M_S, PLANTED_MIN_S = 0.03, 0.3, 0.1
#: a gyro sample within this fraction of its range counts as railed (saturation recovery figure).
RAILED = 0.97
RECOVERED_DEG = 5.0
#: A tracked segment turning faster than this between two source frames is a tracking glitch of the source (a
#: 180° flip in one frame reads 21,600 °/s at 120 Hz), beyond the widest gyro range (1200 °/s) and human limbs.
GLITCH_DPS = 2000.0
#: a segment's samples this close to one of its glitches are left out of the "plausible" figures (the filter
#: recovers from a saturated gyro within its correction time constants, seconds).
GLITCH_GUARD_S = 2.0
DEFAULT_CLIPS = Path(__file__).resolve().parents[2] / "shared" / "data" / "bvh"
GAIT_SKELETON = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"


def plausible_samples(clip: Animation, mapping: Mapping) -> tuple[np.ndarray, float]:
    """(F, D) True where a mapped segment is farther than ``GLITCH_GUARD_S`` from one of its own source glitches,
    and the clip's peak segment rate (°/s)."""
    _, world = clip.forward_kinematics()
    w = world[:, mapping.joint_indices(clip.skeleton)]
    rate = np.degrees(quat.angle_between(w[1:], w[:-1])) * clip.rate_hz  # (F-1, D)
    bad = np.zeros(w.shape[:2], bool)
    bad[1:] = rate > GLITCH_DPS
    guard = round(GLITCH_GUARD_S * clip.rate_hz)
    count = np.concatenate([np.zeros((1, bad.shape[1])), np.cumsum(bad, axis=0)])  # glitches before each frame
    f = np.arange(bad.shape[0])
    near = (count[np.minimum(f + guard + 1, bad.shape[0])] - count[np.maximum(f - guard, 0)]) > 0
    return ~near, float(rate.max()) if rate.size else 0.0


def _estimates(raw: RawBlock, cal: DeviceCalibration, method: str) -> tuple[np.ndarray, np.ndarray]:
    """(times on the device clock, orientations) of one device's raw samples by a baseline method."""
    ok = raw.t_s >= GYRO_STARTUP_S + 1.0 / raw.rate_hz  # as the firmware: no sample from the gyros' turn-on
    g, a, m = cal.gyro.to_units(raw.gyro[ok]), cal.accel.to_units(raw.accel[ok]), cal.mag.to_units(raw.mag[ok])
    if method == "gyro only":
        q = estimate_orientation(g, a, m, raw.rate_hz, FilterParams.paper(gain_k=0.0))
    else:
        q = triad(a, m)
    return raw.t_s[ok], q


def baseline_take(raws: list[RawBlock], cap: SimulatedCapture, chain: Take, method: str) -> Take:
    """An in-memory take of the devices' raw samples estimated by ``method``, on the device clock, with the chain
    take's marks moved onto that clock (the simulated devices' clocks start together, at most 40 ppm apart)."""
    streams = [_estimates(raw, d.calibration, method) for raw, d in zip(raws, cap.devices, strict=True)]
    n = max(t.size for t, _ in streams)
    d = len(streams)
    times = np.full((n, d), np.nan)
    q = np.tile(quat.identity(), (n, d, 1))
    missing = np.ones((n, d), bool)
    for k, (t, qk) in enumerate(streams):
        times[: t.size, k], q[: t.size, k], missing[: t.size, k] = t, qk, False
    valid = ~chain.missing
    offset = float(np.median(chain.sample_time_s[valid] - np.broadcast_to(chain.frame_time_s[:, None],
                                                                           valid.shape)[valid]))
    marks = {k: v + offset for k, v in chain.marks.items()}
    return Take(f"<{method}>", chain.device_ids, raws[0].rate_hz, np.arange(n), np.full(n, np.nan),
                np.full(n, np.nan), times, q, missing, skeleton=chain.skeleton, mapping=chain.mapping, marks=marks)


def _lowest_sole(rel_y: np.ndarray, soles: Soles, k: int) -> np.ndarray:
    cols = np.flatnonzero(soles.foot == k)
    return cols[np.argmin(rel_y[:, cols], axis=1)]


def planted_steps(clip: Animation, soles: Soles, unit_m: float) -> list[tuple[int, int, int]]:
    """(foot, first frame, last frame) of each step of the source: its lowest sole point within
    ``PLANTED_HEIGHT_M`` of the floor (the first frame's lowest sole point) and slower than ``PLANTED_SPEED_M_S``,
    for at least ``PLANTED_MIN_S``."""
    world = sole_positions(clip.skeleton, soles, clip.rotations, clip.translations) + clip.translations[:, :1, :]
    floor = world[0, :, 1].min()
    steps = []
    for k in range(len(soles.feet)):
        low = _lowest_sole(world[..., 1], soles, k)
        f = np.arange(clip.n_frames)
        nxt = np.minimum(f + 1, clip.n_frames - 1)
        speed = np.linalg.norm((world[nxt, low] - world[f, low])[:, [0, 2]], axis=1) * clip.rate_hz * unit_m
        planted = ((world[f, low, 1] - floor) * unit_m < PLANTED_HEIGHT_M) & (speed < PLANTED_SPEED_M_S)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], planted.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if (b - a) / clip.rate_hz >= PLANTED_MIN_S:
                steps.append((k, int(a), int(b - 1)))
    return steps


def foot_slide_cm(anim: Animation, soles: Soles, steps: list[tuple[int, int, int]], unit_m: float) -> float:
    """Mean horizontal slide (cm per step) of a planted foot over the source's planted steps: from the step's first
    to its last frame, of the foot's sole point that moved least (the foot may roll over heel or ball, and
    summing frame-to-frame jitter would make the figure grow with the frame rate)."""
    world = sole_positions(anim.skeleton, soles, anim.rotations, anim.translations) + anim.translations[:, :1, :]
    slides = []
    for k, a, b in steps:
        cols = np.flatnonzero(soles.foot == k)
        slides.append(np.linalg.norm((world[b, cols] - world[a, cols])[:, [0, 2]], axis=1).min())
    return float(np.mean(slides)) * 100.0 * unit_m if slides else float("nan")


def motion_metrics(clip: Animation, baked: Animation, soles: Soles, steps: list[tuple[int, int, int]],
                   torso: tuple[int, int]) -> dict:
    """The hips' horizontal path error (mean and end, % of the source's path), foot slide per step, floor
    penetration and torso (hips→head) direction error of ``baked`` against ``clip``."""
    unit = SUBJECT_HEIGHT_M / clip.skeleton.height()
    path = path_error(clip, baked)
    world = sole_positions(baked.skeleton, soles, baked.rotations, baked.translations) + baked.translations[:, :1, :]
    src_world = sole_positions(clip.skeleton, soles, clip.rotations[:1], clip.translations[:1])
    floor = float((src_world + clip.translations[:1, :1, :])[0, :, 1].min())
    penetration = max(0.0, float(floor - world[..., 1].min())) * 100.0 * unit
    pos_src, _ = clip.forward_kinematics()
    pos, _ = baked.forward_kinematics()
    a, b = torso
    u, v = pos[:, b] - pos[:, a], pos_src[:, b] - pos_src[:, a]
    cos = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    return {"path_m": round(path.path_m, 3), "travel_m": round(path.travel_m, 3),
            "path_mean_cm": round(path.mean_cm, 2), "path_end_cm": round(path.end_cm, 2),
            "path_mean_pct": round(100 * path.mean_fraction, 2), "path_end_pct": round(100 * path.end_fraction, 2),
            "skate_cm_per_step": round(foot_slide_cm(baked, soles, steps, unit), 2),
            "floor_penetration_cm": round(penetration, 2),
            "torso_mean_deg": round(float(np.degrees(np.arccos(np.clip(cos, -1, 1))).mean()), 3)}


def saturation_recovery_s(clip: Animation, baked: Animation, mapping: Mapping, cap: SimulatedCapture,
                          raws: list[RawBlock]) -> list[float]:
    """Per saturation episode (a device's gyro railed, episodes 0.1 s apart), the time from its last railed sample
    until the segment is back within ``RECOVERED_DEG`` of the source (inf if never)."""
    _, rot_src = clip.forward_kinematics()
    _, rot = baked.forward_kinematics()
    joints = mapping.joint_indices(clip.skeleton)
    err = np.degrees(quat.angle_between(rot[:, joints], rot_src[:, joints]))
    out = []
    for k, (raw, dev) in enumerate(zip(raws, cap.devices, strict=True)):
        g = dev.calibration.gyro.to_units(raw.gyro)
        railed = np.abs(g).max(axis=1) >= RAILED * dev.gyro_full_scale_rad_s
        railed &= raw.t_s >= cap.clip_start_s
        t = raw.t_s[railed]
        if t.size == 0:
            continue
        ends = t[np.concatenate([np.diff(t) > 0.1, [True]])]
        for t_end in ends:
            f0 = int(np.ceil((t_end - cap.clip_start_s) * clip.rate_hz))
            back = np.flatnonzero(err[f0:, k] <= RECOVERED_DEG)
            out.append(float(back[0] / clip.rate_hz + f0 / clip.rate_hz - (t_end - cap.clip_start_s))
                       if back.size else float("inf"))
    return out


def write_locomotion(folder: Path) -> list[Path]:
    """The generated locomotion clips (``gait.locomotion`` on the demo clip's skeleton, 60 Hz) as BVH files."""
    folder.mkdir(parents=True, exist_ok=True)
    skeleton = read_bvh(GAIT_SKELETON).skeleton
    paths = []
    for kind in CLIPS:
        path = folder / f"gen_{kind}.bvh"
        write_bvh(locomotion(skeleton, kind), path)
        paths.append(path)
    return paths


def run_clip(path: Path, loss: float, seed: int, workdir: Path) -> dict:
    t0 = time.perf_counter()
    take_path = workdir / f"{path.stem}{SUFFIX}"
    cap = simulate_take(path, take_path, loss=loss, seed=seed, raw=True, overwrite=True,
                        tracker=TrackerSpec(seed=seed))
    sim_s = time.perf_counter() - t0
    simulated_s = cap.clip_start_s + cap.clip.duration_s
    chain = read_take(take_path)
    clip, rate = cap.clip, cap.clip.rate_hz
    baked = bake(chain, fps=rate, reference=False).animation
    untilted = bake(chain, fps=rate, reference=False, tilt=False).animation  # before the acceleration-tilt removal
    anchored = bake(chain, fps=rate)  # with the simulated tracker's reference point fused (its capture stamps)
    chain.position_capture_s.clear()
    estimated = bake(chain, fps=rate)  # the same stream without stamps: its latency estimated from the data
    soles = sole_points(clip.skeleton)
    layout = suggest_layout(clip.skeleton)
    torso = (clip.skeleton.index(layout["pelvis"]), clip.skeleton.index(layout["head"]))
    unit_m = SUBJECT_HEIGHT_M / clip.skeleton.height()
    steps = planted_steps(clip, soles, unit_m)
    rows = {"ours": {**fidelity(clip, baked, cap.mapping).as_dict(), **motion_metrics(clip, baked, soles, steps,
                                                                                       torso)}}
    keep, peak_dps = plausible_samples(clip, cap.mapping)
    legs = [list(cap.mapping.joint_indices(clip.skeleton)).index(clip.skeleton.index(layout[r]))
            for r in LEG_ROLES if clip.skeleton.index(layout[r]) in cap.mapping.joint_indices(clip.skeleton)]
    plausible_steps = [st for st in steps if keep[st[1]:st[2] + 1][:, legs].all()]
    skate_plausible = foot_slide_cm(baked, soles, plausible_steps, unit_m)
    plausible = fidelity(clip, baked, cap.mapping, keep).as_dict() if keep.any() else rows["ours"]
    if not keep.all() and keep.any():
        rows["ours, plausible samples"] = plausible
    rows["ours − tilt removal"] = {**fidelity(clip, untilted, cap.mapping).as_dict(),
                                   **motion_metrics(clip, untilted, soles, steps, torso)}
    if not keep.all() and keep.any():
        rows["− tilt, plausible"] = fidelity(clip, untilted, cap.mapping, keep).as_dict()
    rows["ours + reference point"] = {**fidelity(clip, anchored.animation, cap.mapping).as_dict(),
                                      **motion_metrics(clip, anchored.animation, soles, steps, torso)}
    rows["+ reference, unstamped"] = {**fidelity(clip, estimated.animation, cap.mapping).as_dict(),
                                      **motion_metrics(clip, estimated.animation, soles, steps, torso)}
    stance = stance_pose(clip.skeleton, clip, 0)
    raws = [d.raw for d in cap.devices]
    recovery = saturation_recovery_s(clip, baked, cap.mapping, cap, raws)
    for method in ("gyro only", "accel/mag only"):
        take = baseline_take(raws, cap, chain, method)
        cal = stance_calibration(take, clip.skeleton, cap.mapping, stance=stance)
        anim = bake(take, fps=rate, calibration=cal, tilt=False).animation  # no low-passed accelerometer here
        rows[method] = {**fidelity(clip, anim, cap.mapping).as_dict(), **motion_metrics(clip, anim, soles, steps,
                                                                                         torso)}
    ours = rows["ours"]
    travels = ours["travel_m"] >= TRAVEL_M
    goals = {"rotation": plausible["rot_mean_deg"] <= GOAL_MEAN_DEG and plausible["rot_p95_deg"] <= GOAL_P95_DEG,
             "path": (not travels) or (ours["path_mean_pct"] <= 100 * GOAL_PATH_FRACTION
                                       and ours["path_end_pct"] <= 100 * GOAL_PATH_FRACTION),
             "skate": not (skate_plausible if plausible_steps else ours["skate_cm_per_step"]) > GOAL_SKATE_CM,
             "floor": ours["floor_penetration_cm"] <= GOAL_FLOOR_CM,
             "torso": ours["torso_mean_deg"] <= GOAL_TORSO_DEG,
             "reference": rows["ours + reference point"]["path_mean_cm"] <= GOAL_REFERENCE_CM}
    return {"clip": path.name, "joints": len(clip.skeleton), "frames": clip.n_frames, "duration_s": clip.duration_s,
            "peak_segment_dps": round(peak_dps), "plausible_fraction": round(float(keep.mean()), 4),
            "loss_measured": round(cap.summary.loss_fraction, 5), "simulate_s": round(sim_s, 2),
            "simulated_s": round(simulated_s, 2), "realtime_ratio": round(simulated_s / sim_s, 2),
            "setup_s": round(cap.setup_s, 3), "link_s": round(cap.link_s, 3),
            "steps": len(steps), "source_skate_cm_per_step": round(foot_slide_cm(clip, soles, steps, unit_m), 2),
            "plausible_steps": len(plausible_steps), "skate_plausible_cm_per_step": round(skate_plausible, 2),
            "saturation_episodes": len(recovery),
            "recovery_median_s": round(float(np.median(recovery)), 3) if recovery else None,
            "recovery_max_s": round(float(np.max(recovery)), 3) if recovery else None,
            "reference_lag_ms": {k: round(1000 * b.reference.lag_s, 1) if b.reference else None
                                 for k, b in (("stamped", anchored), ("estimated", estimated))},
            "travels": travels, "methods": rows, "goals": goals, "goal_met": all(goals.values())}


def bench_clips(clips_dir: Path | None, tmp: Path, locomotion: bool = False) -> list[Path]:
    """The clips the bench runs: the BVH files of ``clips_dir`` (default the shared clips), plus the generated
    locomotion clips written under ``tmp`` when no folder is given or ``locomotion`` is asked for."""
    folder = DEFAULT_CLIPS if clips_dir is None else clips_dir
    generated = write_locomotion(tmp / "locomotion") if clips_dir is None or locomotion else []
    return sorted(folder.glob("*.bvh")) + generated


def load_kernels() -> None:
    """Load the compiled kernels (numba's cache: zero-phase filter, sensors, orientation filter) before the first clip
    is timed: a process start-up cost, not the simulation's."""
    from orient2_core.device.eeprom import EepromImage
    from orient2_core.device.firmware import Device
    from orient2_core.device.motion import MotionTrack

    Device(1, EepromImage(), MotionTrack.from_animation(read_bvh(GAIT_SKELETON), 0)).advance_to(0.1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=Path, default=None, help=f"folder of BVH clips (default {DEFAULT_CLIPS} and the "
                    "generated locomotion clips)")
    ap.add_argument("--locomotion", action="store_true", help="also run the generated locomotion clips "
                    f"(orient2_core.sim.gait: {', '.join(CLIPS)} on the demo clip's CMU skeleton)")
    ap.add_argument("--loss", type=float, default=0.01, help="radio packet loss probability (default 0.01)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.clips is not None and not args.locomotion and not any(args.clips.glob("*.bvh")):
        print(f"no .bvh clips in {args.clips}", file=sys.stderr)
        return 1
    results, skipped = [], []
    load_kernels()
    with tempfile.TemporaryDirectory(prefix="orient2-e2e-") as tmp:
        for path in bench_clips(args.clips, Path(tmp), args.locomotion):
            if not args.json:
                print(f"{path.name}: simulating ...", file=sys.stderr, flush=True)
            try:
                results.append(run_clip(path, args.loss, args.seed, Path(tmp)))
            except Orient2Error as exc:
                skipped.append({"clip": path.name, "reason": str(exc)})
                print(f"{path.name}: skipped: {exc}", file=sys.stderr)
    if args.json:
        print(json.dumps({"loss": args.loss, "seed": args.seed, "clips": results, "skipped": skipped}))
    else:
        print(f"\nend-to-end fidelity, {args.loss:.0%} packet loss (rotation: mapped segments' world orientation; "
              "posture: all joints with the source root; hips path: horizontal, % of the source's path; skate: "
              "a foot's slide over the source's planted steps; floor: deepest sole point below the floor; torso: "
              "hips->head direction)")
        print(f"{'clip':<26} {'method':<24} {'rot mean':>8} {'rot p95':>8} {'posture':>8} {'path mean':>14} "
              f"{'path end':>14} {'skate':>9} {'floor':>7} {'torso':>7} {'x ours':>7}")
        for r in results:
            ours = r["methods"]["ours"]["rot_mean_deg"]
            for name, m in r["methods"].items():
                ratio = m["rot_mean_deg"] / ours if ours > 0 else float("inf")
                label = f"{r['clip'][:16]} ({r['frames']} fr)" if name == "ours" else ""
                motion = (f"{m['path_mean_cm']:6.1f} cm {m['path_mean_pct']:4.1f}% {m['path_end_cm']:6.1f} cm "
                          f"{m['path_end_pct']:4.1f}% {m['skate_cm_per_step']:5.2f} cm "
                          f"{m['floor_penetration_cm']:4.1f} cm {m['torso_mean_deg']:6.2f}°"
                          if "path_mean_cm" in m else f"{'':>70}")
                name = f"{name} ({r['plausible_fraction']:.0%})" if "plausible" in name else name
                print(f"{label:<26} {name:<24} {m['rot_mean_deg']:7.2f}° {m['rot_p95_deg']:7.2f}° "
                      f"{m['pos_mean_cm']:5.2f} cm {motion} {ratio:6.1f}x")
            missed = [k for k, ok in r["goals"].items() if not ok]
            rec = (f"{r['saturation_episodes']} gyro saturations, back within {RECOVERED_DEG:g}° in "
                   f"{r['recovery_median_s']:.2f} s median, {r['recovery_max_s']:.2f} s max"
                   if r["saturation_episodes"] else "no gyro saturation")
            travel = "" if r["travels"] else " (n/a: does not travel)"
            print(f"{'':<26} goals (rotation on plausible samples mean ≤ {GOAL_MEAN_DEG:g}°, p95 ≤ "
                  f"{GOAL_P95_DEG:g}°; path ≤ {GOAL_PATH_FRACTION:.0%}{travel}; skate ≤ {GOAL_SKATE_CM:g} cm; "
                  f"floor ≤ {GOAL_FLOOR_CM:g} cm; torso ≤ {GOAL_TORSO_DEG:g}°; with the reference point path ≤ "
                  f"{GOAL_REFERENCE_CM:g} cm): "
                  f"{'met' if not missed else 'NOT met: ' + ', '.join(missed)}")
            ours_m = r["methods"]["ours"]
            print(f"{'':<26} path {ours_m['path_m']:.2f} m ({ours_m['travel_m']:.2f} m start to end), "
                  f"{r['steps']} planted steps (the source's own slide {r['source_skate_cm_per_step']:.2f} cm/step; "
                  f"{r['plausible_steps']} with the leg segments plausible: skate "
                  f"{r['skate_plausible_cm_per_step']:.2f} cm/step); "
                  f"{rec}; loss {r['loss_measured']:.2%}; source peak "
                  f"{r['peak_segment_dps']} °/s; reference latency {r['reference_lag_ms']['stamped']} ms stamped, "
                  f"{r['reference_lag_ms']['estimated']} ms estimated")
            print(f"{'':<26} simulation: {r['simulated_s']:.2f} simulated s in {r['simulate_s']:.2f} s = "
                  f"{r['realtime_ratio']:.1f}x real time (goal ≥ 10x; 15 devices, un-paced, full chain); "
                  f"device set-up {r['setup_s'] / r['simulate_s']:.0%}, simulated link (radio, MAC, firmware) "
                  f"{r['link_s'] / r['simulate_s']:.0%} of it")
        if results:
            wall = sum(r["simulate_s"] for r in results)
            total = sum(r["simulated_s"] for r in results) / wall
            print(f"\nsimulation (15 devices, full chain, un-paced): {total:.1f}x real time over all clips "
                  f"(goal ≥ 10x); device set-up {sum(r['setup_s'] for r in results) / wall:.0%}, simulated link "
                  f"{sum(r['link_s'] for r in results) / wall:.0%} of the wall time")
    return 0 if results and not skipped and all(r["goal_met"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
