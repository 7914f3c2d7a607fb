"""Simulation speed, split by where the time goes: the bench's simulated captures (issue 10: ≥ 10× real time for 15
devices, un-paced, full chain) timed per clip by the wall clock and by CPU seconds of each process.

Per clip, ``simulate_take`` exactly as ``bench/e2e_fidelity.py`` calls it (15 devices, 1 % loss, the simulated
tracker), after one warm-up take: wall seconds and × real time; the device set-up (motion tracks, sensors, filters,
in this process before the emulator forks); CPU seconds of the emulator's process (radio, MAC, 15 firmware devices,
the serve loop: ``getrusage`` of the reaped child) and of this one (set-up, host: pyserial reader, capture engine,
journal). CPU seconds are what a loaded machine blurs least; the wall figure is the goal's. Also the simulated link
alone: ``mac.TdmaNetwork`` of the same 15 devices driven directly through a 10 s capture of the generated walk (no
emulator loop, no host), best of 3, CPU seconds.

``--baseline TREE`` runs the same measurement in another checkout (e.g. ``git archive main`` unpacked; its own
code on ``PYTHONPATH``) alternately with this one, ``--rounds`` times, and prints the ratios (baseline / this).

    .venv/bin/python bench/sim_speed.py [--clips DIR] [--baseline TREE] [--rounds 2] [--link-seconds 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as e2e_fidelity: BLAS on the one core it is timed on

HERE = Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE.parent))

GOAL_X = 10.0


def _cpu(who: int) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def measure(clips_dir: Path | None, link_seconds: float = 10.0) -> dict:
    """Time every clip (this process's code): per clip and total."""
    import e2e_fidelity as e2e

    from orient2_core.sim.simulation import simulate_take
    from orient2_core.sim.tracker import TrackerSpec

    rows = []
    with tempfile.TemporaryDirectory(prefix="orient2-simspeed-") as tmp:
        clips = e2e.bench_clips(clips_dir, Path(tmp))
        if not clips:
            raise SystemExit(f"no .bvh clips in {clips_dir}")
        e2e.load_kernels()
        simulate_take(clips[0], Path(tmp) / "warm.o2take", raw=True, overwrite=True)  # imports, caches
        for clip in clips:
            parent0, child0, wall0 = _cpu(resource.RUSAGE_SELF), _cpu(resource.RUSAGE_CHILDREN), time.perf_counter()
            cap = simulate_take(clip, Path(tmp) / "take.o2take", loss=0.01, seed=0, raw=True, overwrite=True,
                                tracker=TrackerSpec(seed=0))
            wall = time.perf_counter() - wall0
            rows.append({"clip": clip.stem, "simulated_s": cap.clip_start_s + cap.clip.duration_s, "wall_s": wall,
                         "setup_s": cap.setup_s, "link_s": cap.link_s,
                         "child_cpu_s": _cpu(resource.RUSAGE_CHILDREN) - child0,
                         "parent_cpu_s": _cpu(resource.RUSAGE_SELF) - parent0})
    total = {k: sum(r[k] for r in rows) for k in rows[0] if k != "clip"}
    total["link_alone_cpu_s"] = link_alone(link_seconds)
    return {"clips": rows, "total": {"clip": "all clips", **total}, "load": os.getloadavg()}


def link_alone(seconds: float = 10.0, repeats: int = 3) -> float:
    """CPU seconds (best of ``repeats``) of the simulated link alone through a ``seconds`` capture of gen_walk."""
    import e2e_fidelity as e2e

    from orient2_core.body.mapping import suggest_mapping
    from orient2_core.formats.bvh import read_bvh
    from orient2_core.link.basestation import subject_devices
    from orient2_core.link.mac import TdmaNetwork
    from orient2_core.link.radio import Bernoulli
    from orient2_core.sim.gait import locomotion
    from orient2_core.sim.simulation import held_clip

    skeleton = read_bvh(e2e.GAIT_SKELETON).skeleton
    mapping = suggest_mapping(skeleton)
    worn = held_clip(locomotion(skeleton, "walk"), 2.6)
    best = float("inf")
    for _ in range(repeats):
        net = TdmaNetwork(subject_devices(worn, mapping.joints, seed=0, raw=True),
                          addresses=sorted(mapping.device_ids), loss=Bernoulli(0.01), seed=0)
        net.run_until(0.5)
        net.start_capture(64.0)
        t0 = time.process_time()
        net.run_until(net.now + seconds)
        best = min(best, time.process_time() - t0)
    return best


def _line(r: dict) -> str:
    sim = r["simulated_s"]
    return (f"{r['clip']:>16}  {sim:6.2f} s in {r['wall_s']:5.2f} s = {sim / r['wall_s']:5.1f}x   set-up "
            f"{r['setup_s']:5.3f} s   emulator CPU {r['child_cpu_s']:5.2f} s ({sim / r['child_cpu_s']:5.1f}x)   "
            f"host CPU {r['parent_cpu_s']:5.2f} s")


def _in_tree(tree: Path, clips_dir: Path | None, link_seconds: float) -> dict:
    """This script's measurement run with ``tree``'s code (this file, ``tree``'s modules)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, str(HERE), "--json", "--code", str(tree), "--link-seconds", str(link_seconds)]
    cmd += [] if clips_dir is None else ["--clips", str(clips_dir.resolve())]
    out = subprocess.run(cmd, env=env, cwd=tree, check=True, capture_output=True, text=True).stdout
    return json.loads(out.splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=Path, default=None, help="folder of BVH clips (default: the shared clips and "
                    "the generated locomotion clips, as e2e_fidelity)")
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout to compare with, run alternately")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds with --baseline (default 2)")
    ap.add_argument("--link-seconds", type=float, default=10.0, help="simulated seconds of the link-alone capture "
                    "(default 10)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--code", type=Path, default=None, help=argparse.SUPPRESS)  # the tree whose modules to import
    args = ap.parse_args(argv)
    if args.code is not None:
        sys.path.insert(0, str(args.code))
        sys.path.insert(1, str(args.code / "bench"))
    if args.baseline is None:
        result = measure(args.clips, args.link_seconds)
        if args.json:
            print(json.dumps(result))
            return 0
        for r in result["clips"]:
            print(_line(r))
        total = result["total"]
        print(_line(total))
        x = total["simulated_s"] / total["wall_s"]
        print(f"link alone (TdmaNetwork, {args.link_seconds:g} s capture of gen_walk, best of 3): "
              f"{total['link_alone_cpu_s']:.3f} CPU s")
        print(f"simulation over all clips: {x:.1f}x real time (goal ≥ {GOAL_X:g}x: "
              f"{'met' if x >= GOAL_X else 'NOT met'}), load {result['load'][0]:.2f}")
        return 0
    here = HERE.parents[1]
    runs: dict[str, list[dict]] = {"baseline": [], "this": []}
    for _ in range(args.rounds):
        runs["baseline"].append(_in_tree(args.baseline.resolve(), args.clips, args.link_seconds)["total"])
        runs["this"].append(_in_tree(here, args.clips, args.link_seconds)["total"])
    if args.json:
        print(json.dumps(runs))
        return 0
    print(f"{'round':>5} {'tree':>8} {'wall s':>7} {'x real':>7} {'set-up s':>9} {'emulator CPU s':>15} "
          f"{'host CPU s':>11} {'link alone CPU s':>17}")
    for k in range(args.rounds):
        for name in ("baseline", "this"):
            t = runs[name][k]
            print(f"{k + 1:>5} {name:>8} {t['wall_s']:7.2f} {t['simulated_s'] / t['wall_s']:7.1f} "
                  f"{t['setup_s']:9.3f} {t['child_cpu_s']:15.2f} {t['parent_cpu_s']:11.2f} "
                  f"{t['link_alone_cpu_s']:17.3f}")
    best = {name: {key: min(t[key] for t in runs[name]) for key in ("wall_s", "setup_s", "child_cpu_s",
                                                                       "parent_cpu_s", "link_alone_cpu_s")}
            for name in runs}
    ratio = {key: best["baseline"][key] / best["this"][key] for key in best["this"]}
    sim = runs["this"][0]["simulated_s"]
    print(f"best of {args.rounds}, baseline / this: wall {ratio['wall_s']:.2f}, set-up {ratio['setup_s']:.2f}, "
          f"emulator CPU {ratio['child_cpu_s']:.2f}, host CPU {ratio['parent_cpu_s']:.2f}, link alone "
          f"{ratio['link_alone_cpu_s']:.2f}; this "
          f"{sim / best['this']['wall_s']:.1f}x real time (goal ≥ {GOAL_X:g}x), baseline "
          f"{sim / best['baseline']['wall_s']:.1f}x; load {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
