"""Root motion from posed orientations: on generated locomotion clips (exact ground truth: planted feet never
slide) the root's path comes back from the joint rotations alone, batch and streaming; the generator itself keeps
its promises (planted feet still, nothing below the floor)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orient2_core.body.root_motion import RootMotion, RootMotionParams, root_trajectory, sole_points, sole_positions
from orient2_core.errors import MappingError
from orient2_core.formats.bvh import read_bvh
from orient2_core.model import quat
from orient2_core.model.skeleton import Animation, Skeleton
from orient2_core.sim.gait import locomotion

DEMO_CLIP = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"  # shipped: the CMU skeleton


@pytest.fixture(scope="module")
def skeleton() -> Skeleton:
    return read_bvh(DEMO_CLIP).skeleton


def _world_soles(anim: Animation):
    soles = sole_points(anim.skeleton)
    return soles, sole_positions(anim.skeleton, soles, anim.rotations, anim.translations) + anim.translations[:, :1]


def _path_error(anim: Animation, positions: np.ndarray) -> tuple[float, float, float]:
    src = anim.translations[:, 0, [0, 2]]
    path = np.linalg.norm(np.diff(src[::6], axis=0), axis=1).sum()
    err = np.linalg.norm(positions[:, [0, 2]] - src, axis=1)
    return float(err.mean() / path), float(err[-1] / path), float(path)


@pytest.mark.parametrize("kind", ["walk", "turn", "run"])
def test_the_generator_plants_feet_that_do_not_slide(skeleton, kind):
    anim = locomotion(skeleton, kind)
    unit = 1.70 / skeleton.height()
    soles, world = _world_soles(anim)
    assert world[..., 1].min() > -1e-6  # nothing below the floor (y = 0)
    assert np.ptp(anim.translations[:, 0, 2]) * unit > 3.0  # it travels
    for k in range(2):
        sole = world[:, soles.foot == k]
        flat = np.all(sole[..., 1] < 1e-6, axis=1)  # the whole sole on the floor: planted
        assert 0.3 < flat.mean() < 0.9
        moved = np.linalg.norm(np.diff(sole[..., [0, 2]], axis=0), axis=-1).max(axis=1)
        assert moved[flat[1:] & flat[:-1]].max() * unit < 1e-6  # planted feet stay put
    if kind == "run":
        soles_down = np.any(world[..., 1] < 0.005 / unit, axis=1)
        assert (~soles_down).mean() > 0.05  # flight phases


@pytest.mark.parametrize("kind, mean, end, live_bound", [("walk", 0.01, 0.015, 0.02), ("turn", 0.01, 0.015, 0.02),
                                                         ("run", 0.03, 0.04, 0.13), ("dance", 0.01, 0.015, 0.02)])
def test_root_path_from_rotations_alone(skeleton, kind, mean, end, live_bound):
    anim = locomotion(skeleton, kind)
    start = anim.rotations[0], anim.translations[0]
    track = root_trajectory(skeleton, anim.rotations, anim.rate_hz, *start)
    e_mean, e_end, path = _path_error(anim, track.positions)
    assert e_mean < mean and e_end < end, (kind, e_mean, e_end, path)
    assert track.contacts.any(axis=1).mean() > (0.85 if kind == "run" else 0.97)
    moved = Animation(skeleton, anim.rotations, np.concatenate(
        [track.positions[:, None], anim.translations[:, 1:]], axis=1), anim.rate_hz)
    _, world = _world_soles(moved)
    assert world[..., 1].min() >= track.floor_y - 1e-9  # the floor holds
    assert abs(track.floor_y) < 1e-6  # the stance (first frame) stands on the clip's floor
    # streaming: the same detection frame by frame, causal (the body's speed from the past second only)
    live = RootMotion(skeleton, *start, anim.rate_hz)
    positions = np.array([live.step(r) for r in anim.rotations])
    e_mean, e_end, _ = _path_error(anim, positions)
    assert e_mean < live_bound and e_end < live_bound, (kind, e_mean, e_end)  # it lags a run's speeding up


def test_a_heading_turns_the_path_and_a_start_moves_it(skeleton):
    anim = locomotion(skeleton, "walk")
    turn = quat.from_axis_angle([0.0, 1.0, 0.0], np.radians(90.0))
    rot = anim.rotations.copy()
    rot[:, 0] = quat.multiply(turn, rot[:, 0])  # the whole body turned a quarter left
    track = root_trajectory(skeleton, rot, anim.rate_hz, rot[0], anim.translations[0], start_xz=(5.0, -2.0))
    travel = track.positions[-1, [0, 2]] - (5.0, -2.0)
    src = anim.translations[-1, 0, 2] - anim.translations[0, 0, 2]
    np.testing.assert_allclose(travel, [src, 0.0], atol=0.02 * src)  # +Z turned by +90° about up is +X


def test_parameters_and_bad_input(skeleton):
    anim = locomotion(skeleton, "walk").select_frames(slice(0, 240))
    track = root_trajectory(skeleton, anim.rotations, anim.rate_hz, anim.rotations[0], anim.translations[0])
    assert track.contacts[:30].all()  # standing still: both feet down
    noise = quat.from_rotvec(np.random.default_rng(3).normal(0, 0.003, (*anim.rotations.shape[:2], 3)))
    jittery = quat.multiply(anim.rotations, noise)  # 0.2° of noise per joint and frame: feet jitter by millimetres
    strict = root_trajectory(skeleton, jittery, anim.rate_hz, anim.rotations[0], anim.translations[0],
                             params=RootMotionParams(contact_speed_m_s=0.05))
    loose = root_trajectory(skeleton, jittery, anim.rate_hz, anim.rotations[0], anim.translations[0])
    assert strict.contacts.any(axis=1).mean() < 0.5 < loose.contacts.any(axis=1).mean()
    with pytest.raises(MappingError, match="rotations of shape"):
        root_trajectory(skeleton, anim.rotations[:, :5], anim.rate_hz, anim.rotations[0], anim.translations[0])
    legless = Skeleton(("a", "b"), np.array([-1, 0]), np.array([[0.0, 0.0, 0.0], [0.0, 10.0, 0.0]]))
    with pytest.raises(MappingError):
        sole_points(legless)


def test_each_foot_sole_sits_at_its_own_rest_height(skeleton):
    soles = sole_points(skeleton)
    rest = skeleton.rest_positions()
    for k, f in enumerate(soles.feet):
        ys = (rest[soles.joints] + soles.offsets)[soles.foot == k, 1]
        assert np.ptp(ys) < 1e-9 and ys[0] == pytest.approx(min(rest[j][1] for j in soles.joints[soles.foot == k]))
        assert f in soles.joints


def test_demo_prints_the_path_error_beside_the_rotation_error(tmp_path, capsys):
    from orient2_core.cli import main

    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rotation = next(line for line in out.splitlines() if line.startswith("fidelity"))
    path = next(line for line in out.splitlines() if line.startswith("root motion"))
    assert "rotation" in rotation and "deg" in rotation
    walked = float(path.split("walk ")[1].split(" m")[0])
    mean_pct = float(path.split("cm (")[1].split("%")[0])
    assert walked > 3.0 and mean_pct < 10.0  # the demo walk travels, and the baked hips follow it
    baked = read_bvh(tmp_path / "demo.bvh")
    assert np.ptp(baked.translations[:, 0, 2]) * 1.70 / baked.skeleton.height() > 3.0  # in the written BVH too


def test_an_external_reference_point_is_journalled_and_anchors_the_path(skeleton, tmp_path):
    """A simulated camera tracker on the hips (30 Hz, 80 ms latency, 4 mm noise, dropouts and an occlusion) rides
    in the take as a position record; bake finds its latency and pins the path to it (goal ≤ 2 cm mean)."""
    from orient2_core.body.bake import bake
    from orient2_core.body.take import TakeWriter, read_take
    from orient2_core.errors import TakeError
    from orient2_core.sim.simulation import path_error, simulate_take
    from orient2_core.sim.tracker import TrackerSpec

    clip = locomotion(skeleton, "jump")  # the clip the inertial estimate does worst on (flights it cannot see)
    take_path = tmp_path / "t.o2take"
    cap = simulate_take(clip, take_path, tracker=TrackerSpec(latency_s=0.08, seed=4))
    take = read_take(take_path)
    times, ned = take.positions["Hips"]
    assert 0.8 * clip.duration_s * 30 < times.size < clip.duration_s * 30 + 31 and ned.shape == (times.size, 3)
    inertial = path_error(cap.clip, bake(take, fps=clip.rate_hz, reference=False).animation)
    anchored = bake(take, fps=clip.rate_hz)
    fused = path_error(cap.clip, anchored.animation)
    assert fused.mean_cm < 2.0 and fused.end_cm < 3.0 and fused.mean_cm < 0.2 * inertial.mean_cm
    assert anchored.reference is not None and anchored.reference.samples == times.size
    # the simulated tracker stamps its capture instants (arrival minus the latency it reports), as real ones do
    assert anchored.reference.stamped and abs(anchored.reference.lag_s - 0.08) < 1e-9
    np.testing.assert_allclose(take.position_capture_s["Hips"], times - 0.08)
    take.position_capture_s.clear()  # an unstamped stream: the latency is estimated from the data
    estimated = bake(take, fps=clip.rate_hz)
    # (the estimate is poor on a jump, whose flights the inertial path misses: 30 ms here, 55 ms before bake took the
    # acceleration tilt off the body and so changed the inertial point's fast wiggles; bench/README.md)
    assert not estimated.reference.stamped and abs(estimated.reference.lag_s - 0.08) < 0.06
    assert path_error(cap.clip, estimated.animation).mean_cm < min(2.0, 0.5 * inertial.mean_cm)
    assert path_error(cap.clip, bake(take, fps=clip.rate_hz, root_motion=False).animation).mean_cm > 20  # no root
    # the record: appended to a closed take, blocks of a point concatenate; bad samples refused in one line
    with TakeWriter.reopen(take_path) as w:
        w.append_positions("Head", [1.0, 2.0], [[0.0, 0.0, -1.6], [0.1, 0.0, -1.6]])
        w.append_positions("Head", [3.0], [[0.2, 0.0, -1.6]], capture_times_s=[2.96])
        with pytest.raises(TakeError, match="finite"):
            w.append_positions("Head", [4.0], [[np.nan, 0.0, 0.0]])
        with pytest.raises(TakeError, match="capture times"):
            w.append_positions("Head", [4.0, 5.0], [[0.0, 0.0, 0.0]] * 2, capture_times_s=[3.9])
    again = read_take(take_path)
    np.testing.assert_array_equal(again.positions["Head"][0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(again.position_capture_s["Head"], [np.nan, np.nan, 2.96])
    assert again.n_frames == take.n_frames and again.positions["Hips"][0].size == times.size


def test_reference_fusion_finds_the_latency_and_bridges_dropouts():
    """A root drifting slowly off a path (10 cm/s, growing); the stream (the true path, 30 Hz, 70 ms late, a 1 s
    gap) pulls it back."""
    from orient2_core.body.root_motion import fuse_reference

    t = np.arange(600) / 60.0
    step = 2 * np.pi * 1.8 * t  # a walk's speed and sway change with every step: that makes the latency visible
    true = np.stack([np.sin(t) + 0.03 * np.sin(step / 2), 0.02 * np.sin(step), 1.2 * t + 0.03 * np.sin(step)], -1)
    drifting = true + np.stack([0.1 * t, np.zeros_like(t), -0.01 * t**2 + 0.2], axis=-1)
    t_ref = np.arange(0, 10, 1 / 30)
    t_ref = t_ref[(t_ref < 4) | (t_ref > 5)]
    stream = np.stack([np.interp(t_ref, t, true[:, c]) for c in range(3)], axis=-1)
    fused, fit = fuse_reference(drifting, t, np.zeros_like(t[:, None]) + 0.0, t_ref + 0.07, stream)
    assert abs(fit.lag_s - 0.07) < 0.006 and not fit.stamped
    err = np.linalg.norm(fused - true, axis=1)
    assert err[(t < 4) | (t > 5)].max() < 0.01 and err.max() < 0.05  # the gap bridged from both sides
    assert np.linalg.norm(drifting - true, axis=1).mean() > 10 * err.mean()
    # stamped capture instants: no estimate; with 5 mm tracker noise the smoother's noise model finds that noise
    # on the axis where the root does not drift (the others' drift, a ramp and a parabola, is no random walk)
    rng = np.random.default_rng(1)
    noisy = stream + rng.normal(0.0, 0.005, stream.shape)
    fused, fit = fuse_reference(drifting, t, np.zeros_like(true), t_ref + 0.07, noisy, capture_times_s=t_ref)
    assert fit.stamped and abs(fit.lag_s - 0.07) < 1e-9
    assert 0.004 < fit.noise[1] < 0.006, fit.noise
    err = np.linalg.norm(fused - true, axis=1)
    assert err[(t < 4) | (t > 5)].mean() < 0.005  # averaged below the tracker's own noise (8.7 mm in 3-D)


def test_live_anchoring_pulls_a_drifting_stream_back(skeleton):
    """Streaming on a jump (where the feet alone lose the flights) with a 30 Hz hip tracker: anchored within a few
    cm instead of tens."""
    anim = locomotion(skeleton, "jump")
    unit = 1.70 / skeleton.height()
    live, anchored = (RootMotion(skeleton, anim.rotations[0], anim.translations[0], anim.rate_hz) for _ in range(2))
    free = np.array([live.step(r) for r in anim.rotations])
    out = []
    for f, r in enumerate(anim.rotations):
        out.append(anchored.step(r))
        if f % 2 == 0:  # 30 Hz of a 60 Hz clip: the hips' true position
            anchored.anchor(anim.translations[f, 0])
    err_free = np.linalg.norm((free - anim.translations[:, 0])[:, [0, 2]], axis=1).mean() * unit
    err = np.linalg.norm((np.array(out) - anim.translations[:, 0])[:, [0, 2]], axis=1).mean() * unit
    assert err < 0.03 and err_free > 0.3  # the default gain (0.5) at 30 Hz
    # a tracker 100 ms late on a 3 m/s run: compared with where the root was at the capture instant (age_s), the
    # pull stays right; taken as if fresh, it drags the root back toward where the body was 30 cm ago
    anim = locomotion(skeleton, "run")
    late = 6  # frames at 60 Hz
    errs = {}
    for age in (0.0, late / anim.rate_hz):
        rm = RootMotion(skeleton, anim.rotations[0], anim.translations[0], anim.rate_hz)
        out = []
        for f, r in enumerate(anim.rotations):
            out.append(rm.step(r))
            if f % 2 == 0 and f >= late:
                rm.anchor(anim.translations[f - late, 0], age_s=age)
        errs[age] = np.linalg.norm((np.array(out) - anim.translations[:, 0])[:, [0, 2]], axis=1).mean() * unit
    assert errs[late / anim.rate_hz] < 0.06 and errs[late / anim.rate_hz] < 0.3 * errs[0.0], errs
