"""Absurd arguments are refused up front: one line on stderr, a non-zero exit, in well under 5 s of CPU time and
500 MB (each run in its own process, its CPU time and peak RSS measured: what the refusal cost, however loaded the
machine is; wall time only bounds a hang), and nothing written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_basestation import REPO

from orient2_core.formats.bvh import read_bvh, write_bvh
from orient2_core.model.skeleton import Animation

CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
_MEASURE = """
import resource, subprocess, sys, time
t0 = time.monotonic()
run = subprocess.run([sys.executable, "-m", "orient2_core.cli", *sys.argv[1:]], capture_output=True, text=True,
                     stdin=subprocess.DEVNULL)
took = time.monotonic() - t0
usage = resource.getrusage(resource.RUSAGE_CHILDREN)
cpu_s, peak_mb = usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024
sys.stdout.write(f"{run.returncode} {cpu_s:.3f} {took:.3f} {peak_mb:.1f}\\n")
sys.stdout.write(run.stderr)
"""


def refused(*args: str) -> str:
    """Run ``orient2 ARGS`` in a measured process; assert the refusal's shape and return its one stderr line."""
    run = subprocess.run([sys.executable, "-c", _MEASURE, *args], cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    head, *lines = run.stdout.splitlines()
    rc, cpu_s, took_s, peak_mb = head.split()
    assert int(rc) != 0, (args, lines)
    assert float(cpu_s) < 5.0 and float(peak_mb) < 500.0, (args, cpu_s, peak_mb)
    assert float(took_s) < 30.0, (args, took_s)  # a bound on a hang only
    assert len(lines) == 1, (args, lines)
    return lines[0]


@pytest.mark.parametrize("args, says", [
    (["convert", str(CLIP), "OUT.bvh", "--fps", "1e9"], "--fps: 1e9 Hz is outside 1-1000 Hz"),
    (["convert", str(CLIP), "OUT.bvh", "--fps", "100000"], "outside 1-1000 Hz"),
    (["convert", str(CLIP), "OUT.bvh", "--fps", "1e-9"], "outside 1-1000 Hz"),
    (["convert", str(CLIP), "OUT.bvh", "--fps", "nan"], "not a finite number"),
    (["convert", str(CLIP), "OUT.bvh", "--scale", "0"], "--scale: 0 must be greater than 0"),
    (["convert", str(CLIP), "OUT.usda", "--meters-per-unit", "-1"], "--meters-per-unit: -1 must be greater"),
    (["convert", str(CLIP), "OUT.bvh", "--precision", "400"], "--precision: 400 is outside 0-12"),
    (["stream", "--port", "/dev/null", "--seconds", "0"], "--seconds: 0 must be greater than 0"),
    (["stream", "--port", "/dev/null", "--rate", "1e6"], "--rate: 1e6 Hz is outside"),
    (["stream", "--port", "/dev/null", "--devices", "0", "300"], "--devices: 0 is outside 1-254"),
    (["stream", "--port", "/dev/null", "--timeout", "-2"], "--timeout: -2 must be greater than 0"),
    (["record", "--port", "/dev/null", "--skeleton", str(CLIP), "--out", "T.o2take", "--seconds", "-1"],
     "--seconds: -1 must be greater"),
    (["record", "--port", "/dev/null", "--skeleton", str(CLIP), "--out", "T.o2take", "--rate", "0"], "--rate"),
    (["bake", "T.o2take", "--to", "OUT.bvh", "--fps", "0"], "--fps: 0 Hz is outside"),
    (["basestation", "--simulate", "0"], "--simulate: 0 is outside 1-254"),
    (["basestation", "--simulate", "3", "--loss", "1"], "--loss: 1 is not a probability in [0, 1)"),
    (["basestation", "--simulate", "3", "--burst", "0.5"], "--burst: 0.5 must be at least 1"),
    (["simulate", "--bvh", str(CLIP), "--out", "T.o2take", "--loss", "-0.1"], "--loss: -0.1 is not a probability"),
    (["simulate", "--bvh", str(CLIP), "--out", "T.o2take", "--stance", "0"], "--stance: 0 must be greater"),
    (["devices", "--port", "/dev/null", "--window-ms", "0"], "--window-ms: 0 is outside 1-65535"),
    (["calibrate", "--port", "/dev/null", "--device", "1.5"], "--device: '1.5' is not an integer"),
    (["demo", "--seed", "-3"], "--seed: -3 must be at least 0"),
])
def test_absurd_arguments_are_refused_in_one_line(args, says, tmp_path):
    line = refused(*[a.replace("OUT", str(tmp_path / "out")).replace("T.o2take", str(tmp_path / "t.o2take"))
                     for a in args])
    assert says in line and line.startswith(f"orient2 {args[0]}: error:"), line
    assert list(tmp_path.iterdir()) == []


def test_an_output_estimated_too_large_is_refused_before_any_work(tmp_path):
    skeleton = read_bvh(CLIP).skeleton
    long_clip = Animation.rest(skeleton, n_frames=4000, rate_hz=0.1)  # 11 hours at one frame per 10 s
    write_bvh(long_clip, tmp_path / "long.bvh")
    line = refused("convert", str(tmp_path / "long.bvh"), str(tmp_path / "out.bvh"), "--fps", "1000")
    assert "would be about" in line and "GB" in line and "lower --fps" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.bvh"]


@pytest.mark.parametrize("device", ['"1"', "1.5", "true", "1.0"])
def test_a_mapping_with_a_non_integer_device_id_is_refused(device, tmp_path):
    entries = [{"device": k, "joint": "Hips"} for k in (2,)]
    text = json.dumps({"format": "orient2-mapping", "version": 1, "devices": entries})
    bad = tmp_path / "bad.map.json"
    bad.write_text(text.replace('"device": 2', f'"device": {device}'))
    line = refused("simulate", "--bvh", str(CLIP), "--map", str(bad), "--out", str(tmp_path / "t.o2take"))
    assert line.startswith("orient2: error:") and "is not an integer" in line, line
    assert not (tmp_path / "t.o2take").exists()


def test_valid_edges_are_accepted(tmp_path):
    out = tmp_path / "edge.bvh"
    run = subprocess.run([sys.executable, "-m", "orient2_core.cli", "convert", str(CLIP), str(out), "--fps", "1"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    anim = read_bvh(out)
    assert anim.rate_hz == 1.0 and anim.n_frames == int(np.floor(read_bvh(CLIP).duration_s)) + 1
    assert Path(out).stat().st_size > 0
