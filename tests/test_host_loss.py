"""Host loss and port ownership on the real pty, through the real CLI processes: a streaming host killed with
SIGKILL or SIGTERM leaves nothing stuck (``orient2 devices`` lists every device at once), and a second command on
a busy port is refused in one line while the running capture loses no frame."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from test_basestation import REPO, start_cli

from orient2_core.link.basestation import Basestation, simulated_network


def orient2(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "orient2_core.cli", *args], cwd=REPO, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def streaming(base: Basestation, stream: subprocess.Popen, timeout_s: float = 60.0) -> bool:
    """Wait until ``stream``'s capture is under way on ``base`` (however long its interpreter took to start)."""
    deadline = time.monotonic() + timeout_s  # a bound only
    while base.stats["frames_sent"] < 64 and stream.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    return base.stats["frames_sent"] >= 64 and stream.poll() is None


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "SIGTERM"])
def test_a_killed_streaming_host_leaves_every_device_listable_within_5_s(sig):
    with Basestation(simulated_network(6, seed=5)) as base:
        path = base.path
        stream = orient2("stream", "--port", path, "--seconds", "60", "--quiet")
        assert streaming(base, stream)  # discovered, started, streaming
        stream.send_signal(sig)
        stream.wait(timeout=10)
        t0 = time.monotonic()
        devices = subprocess.run([sys.executable, "-m", "orient2_core.cli", "devices", "--port", path], cwd=REPO,
                                 capture_output=True, text=True, timeout=30)
        took_s = time.monotonic() - t0
        assert devices.returncode == 0, devices.stderr
        rows = [line.split()[0] for line in devices.stdout.splitlines()[1:]]
        assert rows == ["1", "2", "3", "4", "5", "6"]
        assert took_s < 5.0, took_s


def test_a_second_command_on_a_busy_port_is_refused_at_once_and_costs_the_capture_nothing():
    with Basestation(simulated_network(6, seed=6)) as base:
        path = base.path
        stream = orient2("stream", "--port", path, "--seconds", "60", "--quiet", "--json")  # until Ctrl-C below
        assert streaming(base, stream)  # the port is the stream's
        for args in (["devices"], ["stream", "--seconds", "1"]):
            t0 = time.monotonic()
            second = subprocess.run([sys.executable, "-m", "orient2_core.cli", *args, "--port", path], cwd=REPO,
                                    capture_output=True, text=True, timeout=30)
            took_s = time.monotonic() - t0
            assert second.returncode != 0 and took_s < 3.0, (second.stderr, took_s)
            lines = second.stderr.strip().splitlines()
            assert len(lines) == 1 and path in lines[0] and "busy" in lines[0], second.stderr
        # the port is taken before the host proper (numpy) loads: a refusal costs an interpreter's start, nothing more
        probe = ("import sys; from orient2_core.cli import main; rc = main(sys.argv[1:]); "
                 "print(rc, 'numpy' in sys.modules)")
        for args in (["devices"], ["stream", "--seconds", "1"]):
            second = subprocess.run([sys.executable, "-c", probe, *args, "--port", path], cwd=REPO,
                                    capture_output=True, text=True, timeout=30)
            assert second.stdout.split() == ["1", "False"], (second.stdout, second.stderr)
            assert "busy" in second.stderr, second.stderr
        assert stream.poll() is None  # streaming all along
        stream.send_signal(signal.SIGINT)
        out, err = stream.communicate(timeout=30)
        assert stream.returncode == 130, err
        stats = json.loads(out)
        assert stats["frames_expected"] >= 64 and stats["frames_received"] == stats["frames_expected"]
        assert stats["loss_fraction"] == 0.0


def test_two_records_started_together_one_records_the_other_is_refused_in_one_line(tmp_path):
    base, path = start_cli("--simulate", "15", "--seed", "7")
    try:
        clip = str(REPO / "examples" / "data" / "cmu_02_01.bvh")
        procs = [orient2("record", "--port", path, "--skeleton", clip, "--out", str(tmp_path / f"t{k}.o2take"),
                         "--seconds", "2", "--stance", "1") for k in range(2)]
        results = [(p.wait(timeout=60), p.stderr.read()) for p in procs]
    finally:
        base.send_signal(signal.SIGINT)
        base.wait(timeout=10)
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 1], results
    refused = next(err for rc, err in results if rc == 1).strip().splitlines()
    assert len(refused) == 1 and "busy" in refused[0] and path in refused[0], refused
    assert sum((tmp_path / f"t{k}.o2take").exists() for k in range(2)) == 1  # the refused one wrote nothing
