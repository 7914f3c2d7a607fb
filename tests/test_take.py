"""The take journal: round trip of every record kind, recovery of truncated and damaged journals, a real
``kill -9`` of a recording process, and flat memory while recording."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from humanoids import MIXAMO, humanoid

from orient2_core.body.mapping import suggest_mapping
from orient2_core.body.stance import calibrate
from orient2_core.body.take import MAGIC, TakeRecoveryWarning, TakeWriter, read_take
from orient2_core.errors import TakeError
from orient2_core.host.network import Frame
from orient2_core.model import quat

REPO = Path(__file__).resolve().parents[1]
RNG = np.random.default_rng(3)
IDS = (3, 7, 11)


def _frames(n: int, start: int = 0) -> tuple[np.ndarray, ...]:
    fn = np.arange(start, start + n)
    host = fn / 64.0 + 0.004
    sample = fn[:, None] / 64.0 + np.array([0.0, 0.001, 0.002])
    q = quat.normalize(RNG.normal(size=(n, len(IDS), 4)))
    missing = RNG.random((n, len(IDS))) < 0.1
    q[missing] = np.nan  # what the network hands over for a device not heard
    return fn, host, sample, q, missing, fn / 64.0 + 1000.0


def test_round_trip_of_every_record(tmp_path):
    sk = humanoid(MIXAMO)
    mapping = suggest_mapping(sk)
    cal = calibrate(sk, mapping, quat.identity((4, 15)), valid_from_s=1.5)
    blocks = [_frames(5, 0), _frames(1, 5), _frames(9, 6)]
    path = tmp_path / "a.o2take"
    with TakeWriter(path, IDS, rate_hz=64.0, skeleton=sk, mapping=mapping, meta={"subject": "s1"}) as w:
        w.mark("stance_start", 0.0)
        for b in blocks:
            w.append_frames(*b)
        w.add_calibration(cal)
        w.mark("capture_start", 0.1)
        w.add_link_stats({"received": 42, "lost": 1})
        assert w.n_frames == 15
    take = read_take(path)
    fn, host, sample, q, missing, frame_t = (np.concatenate(x) for x in zip(*blocks, strict=True))
    assert take.device_ids == IDS and take.rate_hz == 64.0 and take.meta == {"subject": "s1"} and not take.recovered
    assert np.array_equal(take.frame_numbers, fn) and np.array_equal(take.host_time_s, host)
    assert np.array_equal(take.sample_time_s, sample) and np.array_equal(take.missing, missing)
    assert np.array_equal(take.frame_time_s, frame_t)
    assert np.array_equal(take.times_s(), np.repeat(frame_t[:, None], 3, 1))  # the capture clock is the time base
    ok = ~missing
    assert take.quats_raw.dtype == np.int16 and np.array_equal(take.quats_raw[ok], quat.encode_int16(q[ok]))
    assert quat.angle_between(take.quats()[ok], q[ok]).max() < 1e-4  # the int16 wire codec's resolution
    assert np.isfinite(take.quats()).all()  # missing slots are stored as the identity, never NaN
    assert take.skeleton.names == sk.names and np.array_equal(take.skeleton.offsets, sk.offsets)
    assert take.skeleton.end_sites.keys() == sk.end_sites.keys()
    assert take.mapping.joints == mapping.joints
    assert len(take.calibrations) == 1 and take.calibrations[0].valid_from_s == 1.5
    assert np.array_equal(take.calibrations[0].sensor_to_segment, cal.sensor_to_segment)
    assert take.marks == {"stance_start": 0.0, "capture_start": 0.1}
    assert take.link_stats[0]["received"] == 42 and take.link_stats[0]["lost"] == 1
    # float64 storage keeps the quaternions exactly.
    with TakeWriter(tmp_path / "f.o2take", IDS, rate_hz=64.0, quat_dtype="float64") as w:
        w.append_frames(*blocks[0][:5])
    stored = read_take(tmp_path / "f.o2take")
    assert np.array_equal(stored.quats_raw[~blocks[0][4]], blocks[0][3][~blocks[0][4]])
    assert np.array_equal(stored.times_s(), stored.sample_time_s)  # no frame times: each device's own clock


def test_network_frames_are_journaled_as_received(tmp_path):
    fn, host, sample, q, missing, frame_t = _frames(6)
    sample[missing] = np.nan
    frames = [Frame(int(fn[i]), float(host[i]), float(frame_t[i]), IDS, sample[i], q[i],
                    tuple(d for d, m in zip(IDS, missing[i], strict=True) if m)) for i in range(6)]
    with TakeWriter(tmp_path / "n.o2take", IDS, rate_hz=64.0, quat_dtype="float64") as w:
        w.append_network_frames(frames[:4])
        w.append_network_frames(frames[4:])
        with pytest.raises(TakeError, match="has devices"):
            w.append_network_frames([Frame(9, 0.0, 0.0, (3, 7), sample[0, :2], q[0, :2], ())])
    take = read_take(tmp_path / "n.o2take")
    assert np.array_equal(take.missing, missing) and np.array_equal(take.frame_time_s, frame_t)
    assert np.array_equal(take.quats_raw[~missing], q[~missing]) and np.array_equal(take.frame_numbers, fn)


def test_blocks_written_together_are_the_bytes_of_one_call_per_block(tmp_path, monkeypatch):
    """The journal thread hands a backlog of frame blocks to ``append_network_blocks`` at once: the file must be the
    one ``append_network_frames`` per block writes (one FRMS record per block, byte for byte)."""
    monkeypatch.setattr(time, "time", lambda: 1.0e9)  # the header's creation time
    fn, host, sample, q, missing, frame_t = _frames(40)
    sample[missing] = np.nan
    frames = [Frame(int(fn[i]), float(host[i]), float(frame_t[i]), IDS, sample[i], q[i],
                    tuple(d for d, m in zip(IDS, missing[i], strict=True) if m)) for i in range(40)]
    blocks = [frames[0:3], frames[3:4], [], frames[4:21], frames[21:40]]
    for dtype in ("int16", "float64"):
        one, many = tmp_path / f"one-{dtype}.o2take", tmp_path / f"many-{dtype}.o2take"
        with TakeWriter(one, IDS, rate_hz=64.0, quat_dtype=dtype) as w:
            for b in blocks:
                w.append_network_frames(b)
        with TakeWriter(many, IDS, rate_hz=64.0, quat_dtype=dtype) as w:
            w.append_network_blocks(blocks)
            assert w.n_frames == 40
        assert many.read_bytes() == one.read_bytes()
        assert read_take(many).n_frames == 40 and read_take(many).missing.sum() == missing.sum() > 0
    # A block of int16 wire quaternions among float ones keeps its own storage, as one call per block would.
    wire = [Frame(f.number, f.host_time_s, f.frame_time_s, IDS, f.sample_time_s, quat.encode_int16(np.nan_to_num(
        f.quat, nan=0.5)), f.missing) for f in frames[3:6]]
    mixed = [frames[0:3], wire]
    for name, write in (("one", lambda w: [w.append_network_frames(b) for b in mixed]),
                        ("many", lambda w: w.append_network_blocks(mixed))):
        with TakeWriter(tmp_path / f"{name}-mixed.o2take", IDS, rate_hz=64.0) as w:
            write(w)
    assert (tmp_path / "many-mixed.o2take").read_bytes() == (tmp_path / "one-mixed.o2take").read_bytes()


def _write(path: Path, n_blocks: int) -> list[int]:
    """A take of ``n_blocks`` blocks of 4 frames; returns the byte offset where each block record ends."""
    ends = []
    with TakeWriter(path, IDS, rate_hz=64.0) as w:
        for k in range(n_blocks):
            w.append_frames(*_frames(4, 4 * k))
            ends.append(os.fstat(w._fd).st_size)
    return ends


def test_truncated_journal_keeps_every_complete_record(tmp_path):
    path = tmp_path / "t.o2take"
    ends = _write(path, 10)
    full = path.read_bytes()
    for cut in (ends[6] + 3, ends[6] + 20, ends[7] - 1):
        path.write_bytes(full[:cut])
        with pytest.warns(TakeRecoveryWarning, match=r"kept .*\(28 frames\); dropped .*incomplete"):
            take = read_take(path)
        assert take.recovered and np.array_equal(take.frame_numbers, np.arange(28))
    path.write_bytes(full[:ends[6]])  # cut exactly at a record boundary: nothing lost, nothing to warn about
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_take(path).n_frames == 28


def test_damaged_record_in_the_middle_is_skipped_and_the_rest_kept(tmp_path):
    path = tmp_path / "d.o2take"
    ends = _write(path, 10)
    data = bytearray(path.read_bytes())
    data[ends[3] + 40] ^= 0xFF  # a flipped bit inside block 4's payload
    path.write_bytes(bytes(data))
    with pytest.warns(TakeRecoveryWarning, match="bad CRC"):
        take = read_take(path)
    assert np.array_equal(take.frame_numbers, np.r_[0:16, 20:40])


def test_bad_input_is_refused(tmp_path):
    path = tmp_path / "x.o2take"
    path.write_bytes(b"not a take at all")
    with pytest.raises(TakeError, match="bad magic"):
        read_take(path)
    with pytest.raises(TakeError, match="exists already"):
        TakeWriter(path, IDS, rate_hz=64.0)
    with TakeWriter(path, IDS, rate_hz=64.0, overwrite=True) as w:
        with pytest.raises(TakeError, match=r"shape \(2, 3, 4\)"):
            w.append_frames([0, 1], [0, 0], np.zeros((2, 3)), np.zeros((2, 2, 4)))
    assert path.read_bytes().startswith(MAGIC)
    with pytest.raises(TakeError, match="distinct device ids"):
        TakeWriter(tmp_path / "y.o2take", (1, 1), rate_hz=64.0)


_RECORDER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from orient2_core.model import quat
    from orient2_core.body.take import TakeWriter
    path, n_dev = sys.argv[1], 15
    q = quat.encode_int16(quat.normalize(np.random.default_rng(0).normal(size=(1, n_dev, 4))))
    with TakeWriter(path, range(1, n_dev + 1), rate_hz=64.0) as w:
        print("ready", flush=True)
        k, t0 = 0, time.monotonic()
        while True:  # one frame per append, at 64 Hz, the way the recorder hands them over
            now = time.time()
            w.append_frames([k], [now], np.full((1, n_dev), k / 64.0), q)
            k += 1
            time.sleep(max(0.0, t0 + k / 64.0 - time.monotonic()))
""")


def test_kill_9_while_recording_loses_at_most_100_ms(tmp_path):
    path = tmp_path / "killed.o2take"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for delay_s in (0.7, 1.13):
        if path.exists():
            path.unlink()
        proc = subprocess.Popen([sys.executable, "-c", _RECORDER, str(path)], stdout=subprocess.PIPE, env=env,
                                stdin=subprocess.DEVNULL)
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(delay_s)
        killed_at = time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert proc.returncode == -signal.SIGKILL
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TakeRecoveryWarning)  # a record cut mid-write is fine and warned about
            take = read_take(path)
        assert take.n_frames > 0.5 * 64 * delay_s
        assert np.array_equal(take.frame_numbers, np.arange(take.n_frames))  # every complete frame, in order
        lost_s = killed_at - take.host_time_s[-1]
        assert lost_s <= 0.1, f"the last {lost_s * 1000:.0f} ms were lost"


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="peak RSS is read from Linux's /proc (VmHWM)")
def test_recording_memory_is_flat(tmp_path):
    """Ten minutes of 15 devices at 64 Hz, appended a frame at a time: peak RSS stays far below 200 MB and does not
    grow with the length of the take (1 minute vs 10 minutes)."""
    script = textwrap.dedent("""
        import sys
        from pathlib import Path
        import numpy as np
        from orient2_core.model import quat
        from orient2_core.body.take import TakeWriter
        n = int(sys.argv[2])
        q = quat.encode_int16(quat.normalize(np.random.default_rng(0).normal(size=(64, 15, 4))))
        t = np.arange(64) / 64.0
        with TakeWriter(sys.argv[1], range(1, 16), rate_hz=64.0, fsync_interval_s=10.0) as w:
            for k in range(0, n, 64):
                w.append_frames(np.arange(k, k + 64), t + k / 64, np.repeat(t[:, None] + k / 64, 15, 1), q)
        # VmHWM, not ru_maxrss: Linux carries the forking parent's (the test runner's) peak across exec in the latter
        hwm = next(line for line in Path("/proc/self/status").read_text().splitlines() if line.startswith("VmHWM:"))
        print(int(hwm.split()[1]) // 1024)
    """)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    peaks = []
    for minutes in (1, 10):
        out = subprocess.run([sys.executable, "-c", script, str(tmp_path / f"{minutes}.o2take"), str(minutes * 3840)],
                             capture_output=True, text=True, env=env, check=True, stdin=subprocess.DEVNULL)
        peaks.append(int(out.stdout.strip()))
    assert peaks[1] < 200 and peaks[1] - peaks[0] < 5, f"peak RSS {peaks} MB"
    take_bytes = (tmp_path / "10.o2take").stat().st_size
    assert take_bytes > 10 * 3840 * 15 * 8  # the data really is on disk, not held in memory
