"""Frame plugins: every frame reaches a fast plugin in order; a slow or failing one never blocks the submitter."""

from __future__ import annotations

import threading
import time

import numpy as np

from orient2_core.host.plugins import PluginRunner, PosedFrame
from orient2_core.model.skeleton import Skeleton

SKEL = Skeleton(names=["root", "child"], parents=np.array([-1, 0]), offsets=np.array([[0.0, 0, 0], [0, 1, 0]]))


def frame(i: int) -> PosedFrame:
    return PosedFrame(time_s=i / 64, host_time_s=time.monotonic(), skeleton=SKEL,
                      local_q=np.tile([1.0, 0, 0, 0], (2, 1)), root_pos=np.zeros(3), held=np.zeros(2, bool))


class Collect:
    def __init__(self, name: str, delay_s: float = 0.0, fail_at: int | None = None) -> None:
        self.name, self.delay_s, self.fail_at = name, delay_s, fail_at
        self.times: list[float] = []
        self.closed = threading.Event()

    def handle(self, f: PosedFrame) -> None:
        if self.fail_at is not None and len(self.times) == self.fail_at:
            raise RuntimeError("receiver broke")
        time.sleep(self.delay_s)
        self.times.append(f.time_s)

    def close(self) -> None:
        self.closed.set()


def test_fast_plugin_gets_every_frame_in_order():
    fast = Collect("fast")
    runner = PluginRunner([fast], max_queued=1000)
    for i in range(500):
        runner.submit(frame(i))
    runner.close()
    assert fast.times == [i / 64 for i in range(500)] and fast.closed.is_set() and runner.dropped["fast"] == 0


def test_slow_plugin_does_not_starve_another():
    slow, fast = Collect("slow", delay_s=0.05), Collect("fast")
    runner = PluginRunner([slow, fast], max_queued=1000)
    for i in range(100):
        runner.submit(frame(i))
        time.sleep(0.002)
    time.sleep(0.2)
    assert len(fast.times) == 100 and len(slow.times) < 20
    runner.close(timeout_s=0.1)


def test_slow_or_failing_plugin_never_blocks_the_capture():
    slow, broken = Collect("slow", delay_s=0.05), Collect("broken", fail_at=1)
    runner = PluginRunner([slow, broken], max_queued=2)
    t0 = time.perf_counter()
    for i in range(200):
        runner.submit(frame(i))
    submit_s = time.perf_counter() - t0
    runner.close()
    assert submit_s < 0.5, f"submitting 200 frames took {submit_s:.2f} s: a slow plugin blocked the capture"
    assert runner.dropped["slow"] > 150 and len(slow.times) + runner.dropped["slow"] >= 195
    assert slow.times == sorted(slow.times) and slow.times[-1] == 199 / 64  # the newest frame is never dropped
    assert "receiver broke" in runner.errors["broken"] and len(broken.times) == 1 and broken.closed.is_set()


def test_a_full_queue_drops_the_oldest_frames_and_counts_them_exactly():
    class Blocked(Collect):
        def __init__(self) -> None:
            super().__init__("blocked")
            self.started, self.go = threading.Event(), threading.Event()

        def handle(self, f: PosedFrame) -> None:
            self.started.set()
            self.go.wait(5.0)
            super().handle(f)

    plugin = Blocked()
    runner = PluginRunner([plugin], max_queued=4)
    runner.submit(frame(0))
    assert plugin.started.wait(5.0)  # frame 0 is being handled: the queue is empty again
    for i in range(1, 50):
        runner.submit(frame(i))
    assert runner.dropped["blocked"] == 45  # frames 1..45 made room for the newer ones
    plugin.go.set()
    runner.close()
    assert plugin.times == [i / 64 for i in (0, 46, 47, 48, 49)]  # everything queued is handed over on close
    assert runner.handled["blocked"] == 5 and runner.dropped["blocked"] == 45 and plugin.closed.is_set()


def test_an_inline_plugin_runs_on_the_submitters_thread_and_a_failing_one_is_switched_off():
    class Inline(Collect):
        inline = True

        def handle(self, f: PosedFrame) -> None:
            self.threads.append(threading.get_ident())
            super().handle(f)

    ok, broken, threaded = Inline("ok"), Inline("broken", fail_at=3), Collect("threaded")
    ok.threads, broken.threads = [], []
    runner = PluginRunner([ok, broken, threaded], max_queued=1000)
    for i in range(50):
        runner.submit(frame(i))  # no exception reaches the capture
    assert ok.times == [i / 64 for i in range(50)]  # handled before submit returned: no queue, no thread
    assert set(ok.threads) == {threading.get_ident()}
    runner.close()
    assert runner.handled == {"ok": 50, "broken": 3, "threaded": 50}
    assert runner.dropped == {"ok": 0, "broken": 0, "threaded": 0}
    assert "receiver broke" in runner.errors["broken"] and len(broken.times) == 3
    assert ok.closed.is_set() and broken.closed.is_set() and threaded.closed.is_set()


def test_the_vmc_sender_is_inline():
    from orient2_core.host.vmc import VmcSender

    sender = VmcSender("127.0.0.1", 9)
    try:
        assert sender.inline and sender._sock.getblocking() is False  # it may run on the capture's thread
    finally:
        sender.close()
