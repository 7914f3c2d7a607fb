"""The basestation emulator in a forked process of its own (``basestation.ForkedStation``), as ``simulate_take``
serves it: a real pty read by real pyserial from the parent, the end state sent back, the child gone after close,
after a failure in the host and when the parent is killed; and the simulated take stays reproducible now that the
host and the link run side by side on different cores."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orient2_core.body.take import read_take
from orient2_core.errors import LinkError
from orient2_core.host.network import Network
from orient2_core.link.basestation import ForkedStation, simulated_network
from orient2_core.model.calibration import encode_calibration
from orient2_core.sim.simulation import simulate_take

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"


def _gone(pid: int, within_s: float) -> bool:
    """The process ``pid`` has exited (and been reaped, or is a zombie) within ``within_s``."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split(") ", 1)[1].startswith("Z"):
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.02)
    return False


def test_forked_station_serves_pyserial_and_sends_back_its_end_state():
    net = simulated_network(4, seed=1)
    with ForkedStation(net, paced=False, final=lambda n: {a: m.stats.sent for a, m in n.devices.items()}) as station:
        pid = station._proc.pid
        assert pid != os.getpid() and os.path.exists(station.path)
        with Network.open(station.path) as host:
            assert [d.address for d in host.discover()] == [1, 2, 3, 4]
            host.start(range(1, 5), rate_hz=64.0)
            frames = list(itertools.islice(host.frames(timeout_s=5.0), 128))
            host.stop(read_status=False)
    assert [f.number for f in frames] == list(range(128))
    assert all(f.present.all() for f in frames)  # no loss configured
    # the child's state came back: its devices sent (at least) the 128 frames' samples, its stats counted them
    assert set(station.final) == {1, 2, 3, 4} and min(station.final.values()) >= 128
    assert station.stats["frames_sent"] >= 128 and station.stats["link_s"] > 0.0
    assert all(m.stats.sent == 0 for m in net.devices.values())  # this process's copy never ran
    assert _gone(pid, 5.0)


def test_forked_station_reports_a_failing_final_and_ends_on_a_host_error():
    with pytest.raises(LinkError, match="the basestation process failed: ZeroDivisionError"):
        with ForkedStation(simulated_network(2), paced=False, final=lambda n: 1 / 0) as station:
            pid = station._proc.pid
    assert _gone(pid, 5.0)
    with pytest.raises(RuntimeError, match="host failed"):
        with ForkedStation(simulated_network(2), paced=False) as station:
            pid = station._proc.pid
            raise RuntimeError("host failed")
    assert _gone(pid, 5.0) and station.final is None


@pytest.mark.parametrize("how", ["SIGKILL", "SIGINT"])
def test_the_child_dies_with_its_parent(how):
    """A parent killed outright (no clean-up at all) or interrupted by Ctrl-C leaves no emulator behind."""
    script = ("import signal, sys, time\n"
              "signal.signal(signal.SIGINT, signal.default_int_handler)\n"  # as in a terminal, however we were started
              "from orient2_core.link.basestation import ForkedStation, simulated_network\n"
              "with ForkedStation(simulated_network(2), paced=False) as station:\n"
              "    print(station._proc.pid, flush=True)\n"
              "    time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        child = int(proc.stdout.readline())
        assert not _gone(child, 0.3)  # serving
        proc.send_signal(signal.SIGKILL if how == "SIGKILL" else signal.SIGINT)
        proc.wait(timeout=10)
        assert _gone(child, 5.0), f"the emulator process {child} outlived its parent ({how})"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    if how == "SIGINT":
        assert "KeyboardInterrupt" in proc.stderr.read()


def test_simulated_take_is_reproducible_with_host_and_link_in_two_processes(tmp_path):
    """cmu_02_01, 15 devices, 1 % loss, seed 0, twice: every frame (number, times, int16 quaternion, missing flag),
    the marks and every raw sample up to the clip's end are equal to the bit, however the two processes were
    scheduled (the un-paced emulator only runs ahead while the host keeps up)."""
    runs = []
    for k in range(2):
        cap = simulate_take(CLIP, tmp_path / f"t{k}.o2take", loss=0.01, seed=0, raw=True)
        take = read_take(tmp_path / f"t{k}.o2take")
        end = cap.clip_start_s + cap.clip.duration_s
        raws = [(d.address, d.raw.t_s[d.raw.t_s <= end], d.raw.gyro[d.raw.t_s <= end]) for d in cap.devices]
        runs.append((take, raws, cap))
    (a, raw_a, cap_a), (b, raw_b, cap_b) = runs
    assert a.n_frames == b.n_frames > 300 and a.marks == b.marks
    for field in ("frame_numbers", "frame_time_s", "sample_time_s", "quats_raw", "missing"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert 0.0 < a.missing.mean() < 0.03  # the 1 % loss (and a few more near the stance edge) is in the take
    assert len(raw_a) == 15 and [r[0] for r in raw_a] == list(range(1, 16))
    for (_, t_a, g_a), (_, t_b, g_b) in zip(raw_a, raw_b, strict=True):
        assert t_a.size > 256 * 5
        np.testing.assert_array_equal(t_a, t_b)
        np.testing.assert_array_equal(g_a, g_b)
    assert [encode_calibration(d.calibration) for d in cap_a.devices] == \
        [encode_calibration(d.calibration) for d in cap_b.devices]
