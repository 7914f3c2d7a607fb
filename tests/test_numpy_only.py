"""What runs inside Blender needs numpy alone: the clip-driven emulator streams from an interpreter whose import path
holds only the core, numpy, pyserial and cobs; the add-on's simulator, live posing, calibration and bake run with
scipy and numba unimportable; ``orient2 calibrate`` on hardware imports no firmware, motion synthesis or scipy."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
ALLOWED = ("numpy", "serial", "cobs")  # what the extension bundles (pyserial, cobs) plus what Blender ships (numpy)


def _bare_path(tmp_path: Path) -> Path:
    """A folder of links to exactly the core and the allowed packages (numpy's bundled libraries with it)."""
    root = tmp_path / "bare"
    root.mkdir()
    (root / "orient2_core").symlink_to(REPO / "orient2_core")
    for name in ALLOWED:
        spec = importlib.util.find_spec(name)
        assert spec is not None and spec.origin is not None
        package = Path(spec.origin).parent
        (root / name).symlink_to(package)
        libs = package.with_name(name + ".libs")
        if libs.is_dir():
            (root / libs.name).symlink_to(libs)
    return root


def _bare_cmd(root: Path, *args: str) -> list[str]:
    """``orient2 ARGS`` in an isolated interpreter (-I: no PYTHONPATH, user site; -S: no site-packages) whose import
    path is the standard library plus ``root``."""
    boot = (f"import sys; sys.path[:0] = [{str(root)!r}]; from orient2_core.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    return [sys.executable, "-I", "-S", "-c", boot, *args]


def test_clip_driven_emulator_streams_with_only_numpy_pyserial_and_cobs(tmp_path: Path) -> None:
    root = _bare_path(tmp_path)
    probe = subprocess.run([sys.executable, "-I", "-S", "-c", f"import sys; sys.path[:0] = [{str(root)!r}]\n"
                            "for m in ('scipy', 'numba', 'pxr'):\n"
                            "    try:\n        __import__(m)\n    except ImportError:\n        print(m, 'missing')"],
                           capture_output=True, text=True, check=True, cwd=tmp_path)
    assert probe.stdout.split("\n")[:3] == ["scipy missing", "numba missing", "pxr missing"]  # the sandbox holds

    station = subprocess.Popen(_bare_cmd(root, "basestation", "--simulate", "15", "--motion", str(CLIP)),
                               cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    try:
        path = station.stdout.readline().strip()
        assert path.startswith("/dev/"), station.stderr.read() if station.poll() is not None else path
        stream = subprocess.run(_bare_cmd(root, "stream", "--port", path, "--seconds", "3", "--json", "--quiet"),
                                cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert stream.returncode == 0, stream.stderr
        stats = json.loads(stream.stdout)
    finally:
        station.terminate()
        _, err = station.communicate(timeout=30)
    assert station.returncode == 0, err
    assert len(stats["devices"]) == 15
    assert stats["frames_received"] >= 0.9 * stats["frames_expected"] > 0
    assert stats["loss_fraction"] < 0.05


BLOCKER = '''
"""Installed at start-up (sitecustomize): scipy and numba cannot be imported, as in Blender's own Python."""
import sys


class _Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("scipy", "numba"):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked: Blender's Python has no scipy or numba)",
                                      name=name)
        return None


sys.meta_path.insert(0, _Blocked())
'''

ADDON_SCRIPT = '''
import sys, time
import numpy as np
for m in ("scipy", "numba"):
    try:
        __import__(m)
    except ModuleNotFoundError:
        pass
    else:
        raise SystemExit(f"{m} should be blocked")
import bpy
import blender_addon
from blender_addon import live
from orient2_core import jit
from orient2_core.body.bake import bake
from orient2_core.body.take import read_take

assert not jit.COMPILED
bpy.ops.wm.read_factory_settings(use_empty=True)
blender_addon.register()
s = bpy.context.scene.orient2
bpy.ops.orient2.import_bvh(filepath=CLIP, scale=0.01, with_motion=False)
assert bpy.ops.orient2.auto_map() == {"FINISHED"}
s.source, s.sim_devices, s.rate_hz, s.sim_clip, s.take_dir = "SIMULATOR", 15, 64.0, CLIP, TAKE_DIR


def run(until, timeout_s=120.0):
    end = time.monotonic() + timeout_s
    while not until():
        assert time.monotonic() < end, "timed out"
        time.sleep(live._tick() or 0.0)


assert bpy.ops.orient2.connect() == {"FINISHED"}  # returns at once; the timer finishes the connection
session = live.current()
run(lambda: not session.connecting)
assert session.simulator is not None and len(session.devices) == 15, session.error
bpy.ops.orient2.calibrate(countdown_s=0.1, window_s=0.3)
run(lambda: session.calibration is not None)
assert bpy.ops.orient2.record() == {"FINISHED"}
take_path = session.take_path
start = session.counters.frames_in
run(lambda: session.counters.frames_in - start >= 64)
assert bpy.ops.orient2.record() == {"FINISHED"}
applied = session.counters.frames_applied
assert bpy.ops.orient2.disconnect() == {"FINISHED"}
bpy.context.scene.render.fps = 64
# at once, as a user may: Bake Take reads the take once its journal has written every frame recorded
assert bpy.ops.orient2.bake_take(push_to_nla=False) == {"FINISHED"}
rig = s.armature
act = rig.animation_data.action
assert act is not None
take = read_take(take_path)
assert take.n_frames >= 64, take.n_frames
assert take.meta["device_filter"] == "ours"  # asked at Connect, as `orient2 record` does: bake models its lean
core = bake(take).animation
assert core.n_frames >= 64
start, end = act.frame_range
assert round(end - start) + 1 == core.n_frames, (act.frame_range, core.n_frames)  # the whole take was baked
leaked = sorted(m for m in sys.modules if m.split(".")[0] in ("scipy", "numba"))
assert not leaked, leaked
blender_addon.unregister()  # bpy 4.5 hangs at exit with the add-on still registered
print("OK", applied, take.n_frames, core.n_frames)
'''


def test_addon_simulator_live_calibration_and_bake_without_scipy_or_numba(tmp_path: Path) -> None:
    pytest.importorskip("bpy")
    if os.name != "posix":
        pytest.skip("the emulated basestation serves a POSIX pseudo-terminal")
    site = tmp_path / "blocker"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCKER)  # also loads in the emulator subprocess the add-on starts
    script = f"CLIP = {str(CLIP)!r}\nTAKE_DIR = {str(tmp_path)!r}\n" + textwrap.dedent(ADDON_SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(REPO)])}
    res = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    ok = [line for line in res.stdout.splitlines() if line.startswith("OK ")]
    assert ok, res.stdout[-2000:]
    _, applied, take_frames, baked = ok[0].split()
    assert int(applied) > 0 and int(take_frames) >= 64 and int(baked) >= 64


CALIBRATE_SCRIPT = '''
import sys
from orient2_core import cli
code = cli.main(["calibrate", "--port", "/dev/orient2-no-such-port", "--device", "1", "--simulated-operator"])
assert code == 1, code  # the command ran up to opening the port, every module it needs imported
print("\\n".join(sorted(sys.modules)))
'''


def test_calibrate_on_hardware_imports_no_firmware_motion_or_scipy() -> None:
    res = subprocess.run([sys.executable, "-c", CALIBRATE_SCRIPT], cwd=REPO, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stderr
    assert "no-such-port" in res.stderr  # one line naming the port
    modules = set(res.stdout.split())
    assert "orient2_core.host.calibration" in modules and "orient2_core.model.calibration_fit" in modules
    leaked = sorted(m for m in modules if m.startswith(("orient2_core.device", "orient2_core.link.basestation",
                                                         "orient2_core.link.mac", "orient2_core.link.radio",
                                                         "orient2_core.sim", "scipy", "numba")))
    assert not leaked, leaked
