"""The capture engine on its own: stance window and calibration on the take's clock, where captures start and end,
end reasons, posed frames for plugins, the journal's writer thread (no fsync on the caller's thread), a take
ended by the program's exit. Frames are the host API's ``Frame`` objects with known orientations."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from orient2_core.body import stance
from orient2_core.body.mapping import suggest_mapping
from orient2_core.body.take import TakeWriter, _read_records, read_take
from orient2_core.errors import MappingError, OutputError
from orient2_core.formats.bvh import read_bvh
from orient2_core.host.capture import Capture, EndReason, Journal, wait_written
from orient2_core.host.network import Frame
from orient2_core.model import quat

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
RATE_HZ = 64.0


@pytest.fixture(scope="module")
def body():
    skeleton = read_bvh(CLIP).skeleton
    return skeleton, suggest_mapping(skeleton)


def _frames(devices: tuple[int, ...], n: int, start: int = 0, seed: int = 1, still: bool = True) -> list[Frame]:
    """``n`` frames from frame number ``start`` at 64 Hz: each device holds a fixed orientation (with 0.2° noise)
    when ``still``, else turns; device k misses every 11th sample, shifted by k."""
    rng = np.random.default_rng(seed)
    base = quat.from_rotvec(np.random.default_rng(0).normal(size=(len(devices), 3)))
    out = []
    for k in range(start, start + n):
        t = k / RATE_HZ
        turn = 0.0 if still else 0.8 * np.sin(2.0 * t)
        q = quat.multiply(quat.from_rotvec(rng.normal(scale=np.radians(0.2), size=(len(devices), 3))
                                           + np.array([turn, 0.0, 0.0])), base)
        ts = np.full(len(devices), t + 5e-4)
        gone = np.array([(k + i) % 11 == 0 for i in range(len(devices))])
        q[gone], ts[gone] = np.nan, np.nan
        missing = tuple(d for d, g in zip(devices, gone, strict=True) if g)
        out.append(Frame(k, 50.0 + t, t, devices, ts, q, missing))
    return out


def _kinds(events) -> list[str]:
    return [e.kind for e in events]


def test_stance_window_after_a_countdown_calibrates_and_starts_the_capture_after_it(tmp_path, body):
    skeleton, mapping = body
    ids = tuple(sorted(mapping.device_ids))
    frames = _frames(ids, 120)
    capture = Capture(ids, RATE_HZ, skeleton=skeleton, mapping=mapping)
    capture.begin_stance(0.5, countdown_s=0.25)
    capture.start_recording(tmp_path / "a.o2take")
    events = capture.feed(frames[:10])
    assert events == [] and capture.window_state()[:2] == ("stance", "countdown") and capture.calibrating
    assert capture.window_state()[2] == pytest.approx(0.25 - 9 / RATE_HZ)
    with pytest.raises(MappingError, match="calibrate in the stance first"):
        capture.begin_heading(0.5)  # the heading pose is judged against a stance calibration
    events = capture.feed(frames[10:48])
    assert _kinds(events) == ["stance_started"] and capture.window_state()[:2] == ("stance", "hold")
    events = capture.feed(frames[48:49])  # t = 0.75: the window's last frame
    assert events == [] and capture.calibration is None
    events = capture.feed(frames[49:])  # the first frame past the window closes it
    assert _kinds(events) == ["calibrated", "capture_started"]
    cal = events[0].calibration
    # the same calibration the core computes from the window's frames (t in [0.25, 0.75]: frames 16..48)
    cols = [ids.index(d) for d in mapping.device_ids]
    q = np.array([f.quat[cols] for f in frames[16:49]])
    want = stance.calibrate(skeleton, mapping, q, missing=np.isnan(q[..., 0]))
    np.testing.assert_allclose(cal.sensor_to_segment, want.sensor_to_segment, atol=1e-12)
    assert cal.n_samples == 33 and cal.valid_from_s == pytest.approx(48 / RATE_HZ)
    assert np.all(cal.spread_deg < 0.5)  # the devices held still (0.2° noise)
    summary = capture.stop(EndReason.STOP, {"frames_expected": 120})
    assert capture.wait(5.0)
    take = read_take(tmp_path / "a.o2take")
    assert take.n_frames == 120 == summary.frames and summary.stance_frames == 33
    assert take.marks == pytest.approx({"stance_start": 16 / RATE_HZ, "stance_end": 48 / RATE_HZ,
                                        "capture_start": 49 / RATE_HZ, "capture_end": 119 / RATE_HZ})
    assert len(take.calibrations) == 1 and take.link_stats[-1]["frames_expected"] == 120
    assert take.link_stats[-1]["end_reason"] == "stop" and take.link_stats[-1]["capture"]["frames"] == 120
    assert summary.capture_s == pytest.approx(70 / RATE_HZ)


def test_a_take_of_given_length_ends_itself_two_frames_past_its_end(tmp_path, body):
    skeleton, mapping = body
    ids = tuple(sorted(mapping.device_ids))
    calls = []
    capture = Capture(ids, RATE_HZ, skeleton=skeleton, mapping=mapping,
                      link_stats=lambda: calls.append(1) or {"from": "link"})
    frames = _frames(ids, 200)
    capture.feed(frames[:10])
    capture.start_recording(tmp_path / "b.o2take", seconds=1.0, capture_start_s=9.5 / RATE_HZ)
    ended = None
    assert _kinds(capture.feed(frames[10:11])) == ["capture_started"]  # at once: no stance window pending
    for i, f in enumerate(frames[11:], start=11):
        events = capture.feed([f])
        if events:
            assert _kinds(events) == ["take_ended"]
            ended = i, events[0].summary
            break
    # capture 9.5/64 .. 73.5/64; the take ends with the frame at or past 73.5/64 + 2/64, frame 76
    assert ended[0] == 76 and ended[1].reason is EndReason.COMPLETE and calls == [1]
    assert not capture.recording
    capture.feed(frames[77:90])  # the capture goes on without a take
    assert capture.wait(5.0)
    take = read_take(tmp_path / "b.o2take")
    np.testing.assert_array_equal(take.frame_numbers, np.arange(10, 77))
    assert take.marks["capture_start"] == 9.5 / RATE_HZ
    assert take.marks["capture_end"] == pytest.approx(9.5 / RATE_HZ + 1.0, abs=1e-12)
    assert take.link_stats[-1]["from"] == "link" and take.link_stats[-1]["end_reason"] == "complete"


def test_calibrated_capture_hands_every_posed_frame_to_the_plugins(tmp_path, body):
    skeleton, mapping = body
    ids = tuple(sorted(mapping.device_ids))

    class Collect:
        name = "collect"

        def __init__(self) -> None:
            self.frames, self.closed = [], False

        def handle(self, frame) -> None:
            self.frames.append(frame)
            time.sleep(0.001)  # slower than the caller: frames queue, never block it

        def close(self) -> None:
            self.closed = True

    plugin = Collect()
    still = _frames(ids, 40)
    cols = [ids.index(d) for d in mapping.device_ids]
    q = np.array([f.quat[cols] for f in still])
    cal = stance.calibrate(skeleton, mapping, q, missing=np.isnan(q[..., 0]))
    capture = Capture(ids, RATE_HZ, skeleton=skeleton, mapping=mapping, calibration=cal, plugins=[plugin],
                      meters_per_unit=0.01)
    moving = _frames(ids, 3, start=40, still=False)
    capture.feed(moving)
    capture.close()
    assert plugin.closed and len(plugin.frames) == 3
    poser = stance.Poser(skeleton, cal)  # the core's single-frame posing of the same frames
    for posed, f in zip(plugin.frames, moving, strict=True):
        local, held = poser.pose_frame(f.quat[cols], np.isnan(f.quat[cols, 0]))
        np.testing.assert_allclose(posed.local_q, local, atol=1e-12)
        np.testing.assert_array_equal(posed.held, held)
        assert posed.time_s == f.frame_time_s and posed.host_time_s == f.host_time_s
        assert posed.skeleton is skeleton and posed.meters_per_unit == 0.01 and "live" in posed.flags
        np.testing.assert_allclose(posed.root_pos, cal.stance_translations[0])


def test_the_journal_writes_and_fsyncs_off_the_callers_thread(tmp_path, body, monkeypatch):
    skeleton, mapping = body
    ids = tuple(sorted(mapping.device_ids))
    threads = []
    real_fsync = os.fsync

    def fsync(fd):  # the real fsync, noting which thread calls it
        threads.append(threading.current_thread().name)
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    capture = Capture(ids, RATE_HZ, skeleton=skeleton, mapping=mapping)
    capture.start_recording(tmp_path / "c.o2take")
    for k in range(0, 64, 8):
        capture.feed(_frames(ids, 8, start=k))
        time.sleep(0.03)  # fsyncs come every 100 ms of appending
    capture.stop()
    assert capture.wait(5.0)
    assert len(threads) >= 3 and all(name.startswith("orient2-journal") for name in threads), threads
    assert read_take(tmp_path / "c.o2take").n_frames == 64


def test_a_journal_that_falls_behind_writes_one_record_per_block_byte_for_byte(tmp_path, monkeypatch):
    """The journal's thread takes a backlog of frame blocks at once: the file's frame records are still exactly
    those of one ``append_network_frames`` per block handed over (the path before the batched writer)."""
    ids = (2, 5, 9)
    frames = _frames(ids, 300, still=False)
    handed: list[list[Frame]] = []
    batches: list[int] = []
    gate = threading.Event()
    real_append, real_blocks = Journal.append, TakeWriter.append_network_blocks

    def append(self, block):  # the real hand-over, noting each block
        handed.append(list(block))
        real_append(self, block)

    def blocks(self, run):  # the real writer, held until the capture has queued a backlog
        gate.wait(10.0)
        batches.append(len(run))
        real_blocks(self, run)

    monkeypatch.setattr(Journal, "append", append)
    monkeypatch.setattr(TakeWriter, "append_network_blocks", blocks)
    capture = Capture(ids, RATE_HZ)
    capture.start_recording(tmp_path / "behind.o2take")
    for frame in frames:
        capture.feed([frame])
    gate.set()
    capture.stop()
    assert capture.wait(5.0) and capture.journal is None
    assert max(batches) > 1 and sum(len(b) for b in handed) == 300 and len(handed) == 100  # blocks of 3 frames
    with TakeWriter(tmp_path / "one.o2take", ids, rate_hz=RATE_HZ) as w:
        for block in handed:
            w.append_network_frames(block)

    def frame_records(path):
        records, notes = _read_records((tmp_path / path).read_bytes())
        assert not notes
        return [bytes(payload) for tag, payload in records if tag == b"FRMS"]

    assert frame_records("behind.o2take") == frame_records("one.o2take")
    assert len(frame_records("one.o2take")) == len(handed)


def test_a_take_just_stopped_is_read_whole_once_wait_written_returns(tmp_path, monkeypatch):
    """Stop returns at once with the last block still queued; a reader (Bake Take) waits for that take's journal,
    and only for a take that ended: one still recording is read as far as it is written."""
    ids = (2, 5, 9)
    gate = threading.Event()
    real_blocks = TakeWriter.append_network_blocks

    def blocks(self, run):  # the real writer, held as a slow disk would hold it
        gate.wait(10.0)
        real_blocks(self, run)

    monkeypatch.setattr(TakeWriter, "append_network_blocks", blocks)
    capture = Capture(ids, RATE_HZ)
    path = tmp_path / "slow.o2take"
    capture.start_recording(path)
    capture.feed(_frames(ids, 40))
    other = Capture(ids, RATE_HZ)
    other.start_recording(tmp_path / "still.o2take")  # recording, not ended: not waited for
    other.feed(_frames(ids, 5))
    t0 = time.monotonic()
    assert wait_written(tmp_path / "still.o2take", 5.0) and time.monotonic() - t0 < 1.0
    capture.stop()
    assert not wait_written(path, 0.2)  # the writer is held: the take is not whole on disk yet
    threading.Timer(0.3, gate.set).start()
    assert wait_written(path, 5.0)
    take = read_take(path)
    assert take.n_frames == 40 and "capture_end" in take.marks
    assert wait_written(tmp_path / "never recorded.o2take", 0.0)
    other.stop()
    assert other.wait(5.0)


def test_a_take_that_cannot_be_written_ends_with_an_error_and_an_existing_one_is_refused(tmp_path, body):
    skeleton, mapping = body
    ids = tuple(sorted(mapping.device_ids))
    capture = Capture(ids, RATE_HZ, skeleton=skeleton, mapping=mapping)
    capture.start_recording(tmp_path / "no such folder" / "d.o2take")  # the file is opened on the writer thread
    assert capture.journal.wait(5.0)
    events = capture.feed(_frames(ids, 2))
    assert _kinds(events) == ["capture_started", "take_ended"] and events[1].summary.reason is EndReason.ERROR
    assert "No such file" in events[1].summary.error and not capture.recording
    (tmp_path / "e.o2take").write_bytes(b"keep")
    with pytest.raises(OutputError, match="--overwrite"):
        capture.start_recording(tmp_path / "e.o2take")
    assert (tmp_path / "e.o2take").read_bytes() == b"keep" and not capture.recording


def test_a_program_that_exits_while_recording_ends_the_take_with_reason_quit(tmp_path):
    out = tmp_path / "q.o2take"
    script = f"""
import sys
sys.path.insert(0, {str(REPO / 'tests')!r})
from test_capture import _frames
from orient2_core.host.capture import Capture
capture = Capture((1, 2, 3), 64.0)
capture.start_recording({str(out)!r})
for k in range(0, 640, 64):
    capture.feed(_frames((1, 2, 3), 64, start=k))
"""  # ... and exits without stopping: the journal still holds frames when the interpreter ends
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-c", script], env=env, check=True, timeout=60)
    take = read_take(out)
    assert not take.recovered and take.n_frames == 640
    assert take.link_stats[-1]["end_reason"] == "quit" and take.marks["capture_end"] == 639 / RATE_HZ
