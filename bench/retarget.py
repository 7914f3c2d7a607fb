"""Retarget accuracy per character: limb directions relative to the body, character vs the actor's bake.

For each character of the acceptance matrix (tests/test_retarget_blender.py: BVH-imported, Mixamo through FBX,
Rigify generated, UE5 A-pose, VRM A-pose, Biped under a parent) one simulated take is baked on the actor skeleton,
then driven onto the character live (every frame in turn, evaluated in between) and baked to an Action, on real bpy; the
directions of 11 limb segments in a body frame from joint positions read back from Blender are compared with the
actor's. Baseline, same run: the naive copy of each role's local rotation onto the character's bone (no rest
alignment, no chains), measured in the core on the character's skeleton.

    PYTHONPATH=$PWD .venv/bin/python bench/retarget.py [--seconds 2] [--only rigify ...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from orient2_core.body.bake import bake  # noqa: E402
from orient2_core.body.retarget import direction_errors_deg, limb_directions  # noqa: E402
from orient2_core.body.take import read_take  # noqa: E402
from orient2_core.formats.bvh import read_bvh  # noqa: E402
from orient2_core.model import quat  # noqa: E402
from orient2_core.model.skeleton import Animation  # noqa: E402
from orient2_core.sim.simulation import simulate_take  # noqa: E402


def naive_errors(ch, actor: Animation) -> np.ndarray:
    """The baseline: each role's local rotation copied as it is onto the character's bone."""
    rt = ch.retarget
    rot = quat.identity((actor.n_frames, len(rt.target)))
    for role, j in rt.target_roles.items():
        rot[:, j] = actor.rotations[:, rt.source_roles[role]]
    naive = Animation(rt.output_skeleton, rot, np.broadcast_to(rt.target.offsets, (*rot.shape[:2], 3)),
                      actor.rate_hz)
    ps, _ = actor.forward_kinematics()
    pt, _ = naive.forward_kinematics()
    return direction_errors_deg(limb_directions(ps, rt.source_roles), limb_directions(pt, rt.target_roles))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="take length (default 2 s)")
    ap.add_argument("--only", nargs="*", help="these characters only (default: all)")
    ap.add_argument("--clip", default=str(ROOT.parent / "shared" / "data" / "bvh" / "cmu_02_01.bvh"))
    args = ap.parse_args()

    import bpy
    import test_retarget_blender as matrix

    from blender_addon import character

    clip = read_bvh(args.clip)
    clip = clip.select_frames(slice(0, int(args.seconds * clip.rate_hz)))
    tmp = Path(tempfile.mkdtemp(prefix="orient2-bench-retarget-"))
    simulate_take(clip, tmp / "actor.o2take", stance_s=1.0, overwrite=True)
    result = bake(read_take(tmp / "actor.o2take"), fps=30.0)
    actor, stance = result.animation, result.calibrations[0].stance_rotations
    print(f"bpy {bpy.app.version_string}; take: {args.seconds:g} s of {Path(args.clip).name}, baked at 30 fps "
          f"({actor.n_frames} frames); 11 limb segments; errors in degrees")
    head = (f"{'character':<12} {'bones':>5} {'live mean':>9} {'p95':>6} {'bake mean':>9} {'p95':>6} "
            f"{'naive mean':>10} {'p95':>6} {'ratio':>6} {'live ms':>7} {'p99':>6} {'eval ms':>7}")
    print(head)
    for name in args.only or matrix.CHARACTERS:
        t0 = time.perf_counter()
        out = matrix.errors_for(name, actor, stance, tmp)
        obj = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o.name != "metarig")
        ch = character.Character(obj, actor.skeleton, source_stance=stance)
        ch.pose_frame(actor.rotations[0], actor.translations[0])  # first-call set-up out of the timing
        layer = bpy.context.view_layer
        live_ms, eval_ms = [], []
        for f in range(0, actor.n_frames, 2):  # a frame's work, then Blender's evaluation (what a redraw does)
            t1 = time.perf_counter()
            ch.pose_frame(actor.rotations[f], actor.translations[f])
            t2 = time.perf_counter()
            layer.update()
            live_ms.append((t2 - t1) * 1e3)
            eval_ms.append((time.perf_counter() - t2) * 1e3)
        naive = naive_errors(ch, actor)
        live, baked = out["live"], out["bake"]
        print(f"{name:<12} {len(ch.skeleton):>5} {live.mean():>9.2f} {np.percentile(live, 95):>6.2f} "
              f"{baked.mean():>9.2f} {np.percentile(baked, 95):>6.2f} {naive.mean():>10.1f} "
              f"{np.percentile(naive, 95):>6.1f} {naive.mean() / max(baked.mean(), 1e-9):>6.0f}"
              f" {np.median(live_ms):>7.1f}"
              f" {np.percentile(live_ms, 99):>6.1f} {np.median(eval_ms):>7.1f}"
              f"   ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("ratio: naive mean / bake mean; live ms: one pose_frame (retarget + write: our work on the main thread,"
          " median and p99, every 2nd frame); eval ms: the depsgraph evaluation that pose then costs Blender"
          " (view_layer.update, what a redraw does; median)")
    sys.stdout.flush()
    matrix.end_bpy4_process(0)  # bpy 4.x after a Rigify generation: would not exit (tests/test_retarget_blender.py)
    return 0


if __name__ == "__main__":
    sys.exit(main())
