"""End to end through the real chain: ``orient2 simulate`` (firmware devices → radio → basestation emulator on a pty →
pyserial → host → take) → ``orient2 bake`` gives the clip's frames one for one within the fidelity goal; the fidelity
bench takes any folder of clips (other skeletons, tab-separated files) and says clearly which it cannot lay out."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from orient2_core.body.mapping import suggest_mapping
from orient2_core.cli import main
from orient2_core.formats.bvh import read_bvh, write_bvh
from orient2_core.model import quat
from orient2_core.model.skeleton import Animation, Skeleton
from orient2_core.sim.simulation import fidelity, held_clip

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import e2e_fidelity  # noqa: E402
import sim_speed  # noqa: E402
from humanoids import BIPED, MIXAMO, humanoid  # noqa: E402


def test_simulate_then_bake_gives_the_clip_frame_for_frame(tmp_path, capsys):
    piece = read_bvh(CLIP).select_frames(slice(0, 150))  # 1.25 s of walking
    clip = tmp_path / "piece.bvh"
    write_bvh(piece, clip)
    take, out = tmp_path / "piece.take", tmp_path / "baked.bvh"
    assert main(["simulate", "--bvh", str(clip), "--out", str(take), "--loss", "0.01", "--stance", "1",
                 "--quiet"]) == 0
    assert f"--fps {piece.rate_hz:g}" in capsys.readouterr().out
    assert main(["bake", str(take), "--to", str(out), "--fps", f"{piece.rate_hz:g}"]) == 0
    baked = read_bvh(out)
    assert baked.n_frames == piece.n_frames and baked.rate_hz == pytest.approx(piece.rate_hz)
    assert baked.skeleton.names == piece.skeleton.names
    f = fidelity(piece, baked, suggest_mapping(piece.skeleton))
    assert f.rot_mean_deg <= 3.0 and f.rot_p95_deg <= 8.0, f
    assert f.pos_mean_cm <= 5.0, f
    # the stance period is left out: the first baked frame is the clip's first, not the held pose before it
    # (the same pose here), and the last is the clip's last
    _, w_src = piece.forward_kinematics()
    _, w_out = baked.forward_kinematics()
    joints = suggest_mapping(piece.skeleton).joint_indices(piece.skeleton)
    moved = np.degrees(quat.angle_between(w_src[-1, joints], w_src[0, joints])).max()
    assert moved > 20.0
    assert np.degrees(quat.angle_between(w_out[-1, joints], w_src[-1, joints])).mean() < 4.0


def test_simulate_refuses_a_skeleton_with_no_layout(tmp_path, capsys):
    chain = Skeleton(("a", "b", "c"), np.array([-1, 0, 1]), np.array([[0, 0, 0], [0, 10, 0], [0, 10, 0.0]]))
    anim = Animation(chain, quat.identity((5, 3)), np.broadcast_to(chain.offsets, (5, 3, 3)).copy(), 60.0)
    write_bvh(anim, tmp_path / "chain.bvh")
    assert main(["simulate", "--bvh", str(tmp_path / "chain.bvh"), "--out", str(tmp_path / "x.take")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("orient2: error:") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.take").exists()


def _smooth_motion(skeleton: Skeleton, seconds: float, rate_hz: float, seed: int) -> Animation:
    """Gentle sinusoidal joint rotations (a few degrees at ~1 Hz), as a body moves."""
    rng = np.random.default_rng(seed)
    t = np.arange(round(seconds * rate_hz)) / rate_hz
    amp = rng.uniform(0.05, 0.35, (len(skeleton), 3))
    freq = rng.uniform(0.5, 1.5, (len(skeleton), 3))
    phase = rng.uniform(0, 2 * np.pi, (len(skeleton), 3))
    rotvec = amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase) - amp * np.sin(phase)
    trans = np.broadcast_to(skeleton.offsets, (t.size, len(skeleton), 3)).copy()
    return Animation(skeleton, quat.from_rotvec(rotvec), trans, rate_hz)


def test_fidelity_bench_takes_other_skeletons_and_tab_separated_files(tmp_path, capsys):
    folder = tmp_path / "clips"
    folder.mkdir()
    big = humanoid(MIXAMO, big=True)
    assert len(big) == 42
    write_bvh(_smooth_motion(big, 1.0, 60.0, 1), folder / "mixamo42.bvh")
    biped = humanoid(BIPED)
    assert len(biped) == 21
    write_bvh(_smooth_motion(biped, 0.8, 30.0, 2), folder / "biped21.bvh")
    small = read_bvh(CLIP).select_frames(slice(0, 60))
    write_bvh(small, tmp_path / "spaces.bvh")
    tabbed = re.sub(r"[ ]+", "\t", (tmp_path / "spaces.bvh").read_text())
    (folder / "tabs.bvh").write_text(tabbed)
    chain = Skeleton(("a", "b", "c"), np.array([-1, 0, 1]), np.array([[0, 0, 0], [0, 10, 0], [0, 10, 0.0]]))
    write_bvh(Animation(chain, quat.identity((5, 3)), np.broadcast_to(chain.offsets, (5, 3, 3)).copy(), 60.0),
              folder / "chain.bvh")
    rc = e2e_fidelity.main(["--clips", str(folder), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert rc == 1  # one clip was skipped
    assert [s["clip"] for s in report["skipped"]] == ["chain.bvh"]
    assert "layout" in report["skipped"][0]["reason"] or "joint" in report["skipped"][0]["reason"]
    by_name = {r["clip"]: r for r in report["clips"]}
    assert set(by_name) == {"mixamo42.bvh", "biped21.bvh", "tabs.bvh"}
    assert by_name["mixamo42.bvh"]["joints"] == 42 and by_name["biped21.bvh"]["joints"] == 21
    assert by_name["tabs.bvh"]["frames"] == 60
    for r in by_name.values():
        ours, gyro, am = (r["methods"][k] for k in ("ours", "gyro only", "accel/mag only"))
        assert r["goals"]["rotation"], r  # random joint wiggles: no gait, so only the rotation goal applies
        assert r["goals"]["floor"] and np.isfinite(ours["path_mean_cm"]) and np.isfinite(ours["torso_mean_deg"])
        assert ours["rot_mean_deg"] <= 3.0 and ours["rot_p95_deg"] <= 8.0
        assert gyro["rot_mean_deg"] > 0.0 and am["rot_mean_deg"] > 0.0  # baselines measured in the same run


def test_held_clip_prepends_the_first_frame():
    anim = read_bvh(CLIP).select_frames(slice(0, 10))
    held = held_clip(anim, 0.5)
    assert held.n_frames == 10 + 60
    np.testing.assert_array_equal(held.rotations[:61], np.repeat(anim.rotations[:1], 61, axis=0))
    np.testing.assert_array_equal(held.rotations[60:], anim.rotations)


def test_subject_devices_sit_mid_segment_so_the_body_accelerates_them():
    from orient2_core.device.motion import GRAVITY_NED, SUBJECT_HEIGHT_M
    from orient2_core.link.basestation import subject_devices
    from orient2_core.model import frames

    anim = read_bvh(CLIP)
    mapping = suggest_mapping(anim.skeleton)
    devices = subject_devices(anim, mapping.joints, seed=5)
    assert [d.device_id for d in devices] == sorted(mapping.device_ids)
    fore = anim.skeleton.index("LeftForeArm")
    dev = devices[sorted(mapping.device_ids).index(
        next(d for d, j in mapping.joints.items() if j == "LeftForeArm"))]
    pos, rot = anim.forward_kinematics()
    elbow_to_wrist = anim.skeleton.offsets[anim.skeleton.index("LeftHand")]
    mid = pos[:, fore] + quat.rotate(rot[:, fore], 0.5 * elbow_to_wrist)
    expected = frames.convert_vectors(frames.NED_FROM_YUP, mid) * SUBJECT_HEIGHT_M / anim.skeleton.height()
    t = anim.times_s()[20:-20]
    sig = dev.motion.evaluate(t)
    assert np.abs(sig.pos_ned_m - expected[20:-20]).max() < 0.01  # within the 8 Hz smoothing of the clip
    # the accelerometer feels the arm's swing: specific force departs from gravity alone by up to several m/s²
    gravity_only = quat.rotate(quat.conjugate(sig.q), -GRAVITY_NED)
    assert np.linalg.norm(sig.acc_m_s2 - gravity_only, axis=1).max() > 2.0
    # every device has its own mounting rotation, which the stance calibration has to find
    _, world = anim.forward_kinematics()
    q_seg = quat.multiply(frames.NED_FROM_YUP, world[0, fore])
    mount = quat.multiply(quat.conjugate(q_seg), dev.motion.evaluate(np.zeros(1)).q[0])
    assert np.degrees(quat.angle_between(mount, quat.identity())) > 5.0


def test_the_speed_bench_splits_a_takes_time_by_process(tmp_path, capsys):
    folder = tmp_path / "clips"
    folder.mkdir()
    piece = read_bvh(CLIP).select_frames(slice(0, 150))
    write_bvh(piece, folder / "piece.bvh")
    assert sim_speed.main(["--clips", str(folder), "--json", "--link-seconds", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    (row,) = report["clips"]
    total = report["total"]
    assert row["clip"] == "piece" and total["clip"] == "all clips"
    # the take as e2e_fidelity simulates it: the 2.6 s lead and stance hold, then the 150 frames
    assert row["simulated_s"] == pytest.approx(round(2.6 * piece.rate_hz) / piece.rate_hz + piece.duration_s)
    assert all(total[k] == pytest.approx(row[k]) for k in row if k != "clip")
    assert 0 < row["setup_s"] < row["wall_s"] and 0 < row["link_s"] < row["wall_s"]
    assert 0 < row["child_cpu_s"] <= 1.05 * row["wall_s"] + 0.05  # the emulator's process ran inside the take
    assert row["parent_cpu_s"] > 0 and total["link_alone_cpu_s"] > 0
    with pytest.raises(SystemExit, match=r"no \.bvh clips"):
        sim_speed.main(["--clips", str(tmp_path / "none"), "--json"])
