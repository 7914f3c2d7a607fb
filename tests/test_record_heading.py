"""``orient2 record --heading-pose``: the operator's prompts, the heading pose's window journalled, the heading and
every strap's yaw estimated from it and used by the bake — against the basestation emulator on a real pty, its
firmware devices worn by a subject who holds the stance, lowers the arms and faces a known bearing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from orient2_core.body.bake import bake
from orient2_core.body.mapping import suggest_mapping
from orient2_core.body.stance import second_stance, stance_pose
from orient2_core.body.take import read_take
from orient2_core.cli import main
from orient2_core.device.motion import min_jerk
from orient2_core.formats.bvh import read_bvh, write_bvh
from orient2_core.link.basestation import Basestation, simulated_network
from orient2_core.model import quat
from orient2_core.model.skeleton import Animation
from orient2_core.sim.simulation import turned

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
FACING_DEG = 40.0
STANCE_S, HOLD_S = 1.5, 2.0


def _subject(path: Path, arms_s: float) -> Animation:
    """The rest pose (the record's stance) held, then the arms lowered over 1 s from ``arms_s`` on and held; the
    subject faces ``FACING_DEG``."""
    skeleton = read_bvh(CLIP).skeleton
    rate = 60.0
    a = stance_pose(skeleton)
    b = second_stance(skeleton, a)
    n_a, n_move, n_b = round(arms_s * rate), round(rate), round(8.0 * rate)
    s = min_jerk(np.arange(1, n_move + 1) / n_move)[:, None]
    rot = np.concatenate([np.repeat(a[0][None], n_a, 0), quat.slerp(a[0][None], b[0][None], s),
                          np.repeat(b[0][None], n_b, 0)])
    anim = turned(Animation(skeleton, rot, np.repeat(a[1][None], rot.shape[0], 0), rate), math.radians(FACING_DEG))
    write_bvh(anim, path)
    return anim


@pytest.fixture()
def subject_station(tmp_path):
    clip = tmp_path / "subject.bvh"
    # The devices' clocks run from the station's start, the capture's from the record's first frame, about a second
    # later (the command starting up, discovery): the arms go down over device time 3 s..4 s, which is after the
    # stance window and before the heading window for any offset in 0..1.5 s (checked below).
    _subject(clip, STANCE_S + 1.5)
    joints = list(suggest_mapping(read_bvh(CLIP).skeleton).joints.values())
    station = Basestation(simulated_network(15, motion=clip, joints=joints, seed=2)).start()
    yield station
    station.close()


def test_record_heading_pose_prompts_journals_and_the_bake_uses_it(tmp_path, subject_station, capsys):
    out = tmp_path / "heading.o2take"
    rc = main(["record", "--port", subject_station.path, "--skeleton", str(CLIP), "--out", str(out),
               "--seconds", "1", "--stance", str(STANCE_S), "--heading-pose", str(HOLD_S)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    err = captured.err
    # the operator is told what to do, in order, after the stance
    order = [err.index(line) for line in ("stand still in the stance pose", "lower both arms 60 deg",
                                          f"hold the heading pose still for {HOLD_S:g} s", "heading pose done")]
    assert order == sorted(order)
    assert "heading from the second pose:" in captured.out
    take = read_take(out)
    offset = float(np.nanmedian(take.sample_time_s[0] - take.frame_time_s[0]))
    assert 0.0 <= offset <= 1.5, f"device clock {offset:.2f} s ahead of the capture's: the subject's timing is off"
    m = take.marks
    assert m["stance_end"] < m["heading_start"] < m["heading_end"] <= m["capture_start"]
    assert m["heading_end"] - m["heading_start"] == pytest.approx(HOLD_S - 0.7, abs=1e-6)
    assert m["capture_end"] - m["capture_start"] == pytest.approx(1.0)
    heading = take.calibrations[-1]
    assert math.degrees(heading.heading_rad) == pytest.approx(FACING_DEG, abs=2.0)
    assert heading.extra["heading_residual_deg"] < 2.0
    # the bake poses with it: the subject's pelvis faces the bearing it faced, not north
    baked = bake(take, root_motion=False)
    assert baked.calibrations[-1] is heading or math.degrees(baked.calibrations[-1].heading_rad) == pytest.approx(
        math.degrees(heading.heading_rad))
    hips = baked.animation.rotations[:, 0]
    assert np.degrees(quat.angle_between(hips, quat.identity())).max() < 3.0  # standing as in the model, not 40° off


def test_record_heading_pose_held_wrong_is_reported_and_the_take_kept(tmp_path, capsys):
    """A subject who never lowers the arms: one clear line, non-zero exit, the take kept with its stance
    calibration and the window marked."""
    clip = tmp_path / "still.bvh"
    _subject(clip, 60.0)  # the arms stay up (the stance again: no rotation between the poses)
    joints = list(suggest_mapping(read_bvh(CLIP).skeleton).joints.values())
    station = Basestation(simulated_network(15, motion=clip, joints=joints, seed=3)).start()
    try:
        out = tmp_path / "still.o2take"
        rc = main(["record", "--port", station.path, "--skeleton", str(CLIP), "--out", str(out), "--seconds", "0.5",
                   "--stance", "1", "--heading-pose", "1.5"])
    finally:
        station.close()
    err = capsys.readouterr().err
    assert rc == 1
    assert "heading pose not usable" in err and "stance's calibration" in err
    take = read_take(out)
    assert len(take.calibrations) == 1 and "heading_start" in take.marks
    assert take.n_frames > 0


def test_record_heading_pose_too_short_is_refused(tmp_path, capsys):
    rc = main(["record", "--port", "/dev/null", "--skeleton", str(CLIP), "--out", str(tmp_path / "x.o2take"),
               "--heading-pose", "0.5"])
    assert rc != 0
    assert "--heading-pose must be at least" in capsys.readouterr().err
    assert not (tmp_path / "x.o2take").exists()
