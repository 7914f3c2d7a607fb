"""VMC out latency: a frame handed out of the host API → its VMC bundle received by another process, on loopback.

The chain measured is the live one of ``orient2 stream --skeleton ... --vmc``: the emulated basestation
(``orient2 basestation --simulate 15``, a subprocess on a pty) → the host API through pyserial → each frame posed
(:class:`~orient2_core.body.stance.Poser`, calibrated from the first half second) → :class:`PluginRunner` →
:class:`VmcSender` on its thread → UDP loopback → a receiver **process** that timestamps each datagram on arrival
(``time.monotonic()``, CLOCK_MONOTONIC, the same clock in every process). Each bundle's ``/VMC/Ext/T`` is the
frame's capture time, which pairs it with the instant the frame left the API. Reported in the same run:

- the **link latency** of those frames (device sample → frame out of the API, the host API's own figure);
- a **raw UDP baseline**: datagrams of a bundle's size, time-stamped, sent at the frame rate from a thread of this
  process to the same receiver — what the OS and scheduler alone add right now;
- the **work** per frame, timed in a hot loop after the run over the frames it posed (posing the frame, making its
  bundle): what is work in the stages and what is waiting; and the garbage collector's pauses during the run.

Goal (issue 13): VMC adds ≤ 1 ms at p99.

    .venv/bin/python bench/vmc_latency.py [--seconds 20] [--devices 15] [--json]
"""

from __future__ import annotations

import gc
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import emulator, live_options, paced, print_headline, print_latencies, print_verdict

from orient2_core.body.mapping import suggest_mapping
from orient2_core.body.stance import calibrate
from orient2_core.formats.bvh import read_bvh
from orient2_core.host.capture import Capture
from orient2_core.host.network import Network, percentiles_ms
from orient2_core.host.plugins import PluginRunner, PosedFrame
from orient2_core.host.vmc import VmcSender, decode_datagram, encode_frame, meters_per_unit
from orient2_core.model import quat

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
RATE_HZ = 64.0

class TimedSender(VmcSender):
    """A VmcSender that notes, per bundle, when the plugin thread took the frame up and when it was sent."""

    def __init__(self, *args: object) -> None:
        super().__init__(*args)
        self.taken_s: dict[float, float] = {}
        self.sent_s: dict[float, float] = {}

    def handle(self, frame: PosedFrame) -> None:
        key = round(frame.time_s, 6)
        self.taken_s[key] = time.monotonic()
        super().handle(frame)
        self.sent_s[key] = time.monotonic()


class TimedRunner(PluginRunner):
    """A PluginRunner that notes when each frame was submitted (after posing, on the capture thread)."""

    submitted_s: dict[float, float]

    def submit(self, frame: PosedFrame) -> None:
        self.submitted_s[round(frame.time_s, 6)] = time.monotonic()
        super().submit(frame)


RECEIVER = r"""
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
s.settimeout(0.2)
print(s.getsockname()[1], flush=True)
got = []
while True:
    try:
        data = s.recv(65536)
    except TimeoutError:
        continue
    t = time.monotonic()
    if data == b"STOP":
        break
    got.append((t, data))
out = sys.stdout.buffer
for t, data in got:
    out.write(repr(t).encode() + b" " + data.hex().encode() + b"\n")
out.flush()
"""


def hot_work_ms(capture: Capture, frames: list, sender: VmcSender) -> dict[str, dict[str, float | None]]:
    """Per-call times (ms) of posing a frame and making its bundle, in a hot loop over ``frames``."""
    poser, columns = capture._poser, capture.columns
    pose_s, encode_s = [], []
    for f in frames * 3:
        q = f.quat[columns]
        t0 = time.perf_counter()
        local, held = poser.pose_frame(q, np.isnan(q[:, 0]))
        t1 = time.perf_counter()
        encode_frame(PosedFrame(f.frame_time_s, 0.0, capture.skeleton, local, np.zeros(3), held,
                                capture.meters_per_unit), sender._plan)
        t2 = time.perf_counter()
        pose_s.append(t1 - t0)
        encode_s.append(t2 - t1)
    return {"pose a frame": percentiles_ms(pose_s), "make its bundle": percentiles_ms(encode_s)}


def main() -> int:
    args = live_options(__doc__.splitlines()[0])

    skeleton = read_bvh(CLIP).skeleton
    receiver = subprocess.Popen([sys.executable, "-c", RECEIVER], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
    port = int(receiver.stdout.readline())
    out_s: dict[float, float] = {}
    stop = threading.Event()
    n = len(skeleton)
    bundle_bytes = len(encode_frame(PosedFrame(0.0, 0.0, skeleton, quat.identity((n,)), np.zeros(3),
                                               np.zeros(n, bool))))

    def raw_baseline(sock: socket.socket) -> None:
        pad = b"\x55" * (bundle_bytes - 11)
        for _ in paced(RATE_HZ, stop):
            sock.sendto(b"RAW" + struct.pack("<d", time.monotonic()) + pad, ("127.0.0.1", port))

    gc_pauses_s: list[float] = []
    gc_started = [0.0]

    def gc_timer(phase: str, info: dict) -> None:
        if phase == "start":
            gc_started[0] = time.perf_counter()
        else:
            gc_pauses_s.append(time.perf_counter() - gc_started[0])

    seen: list = []
    with emulator(args.devices) as station:
        with Network.open(station.path) as net, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            ids = [d.address for d in net.discover()]
            mapping = suggest_mapping(skeleton, ids)
            net.start(ids, rate_hz=RATE_HZ)
            frames = net.frames(seconds=args.seconds + 0.5)
            stance = [next(frames) for _ in range(int(RATE_HZ / 2))]
            order = [ids.index(d) for d in mapping.device_ids]
            q = np.array([f.quat[order] for f in stance])
            calibration = calibrate(skeleton, mapping, q, missing=np.isnan(q[..., 0]))
            sender = TimedSender("127.0.0.1", port)
            runner = TimedRunner([sender])
            runner.submitted_s = {}
            baseline = threading.Thread(target=raw_baseline, args=(raw,), daemon=True)

            def stamped():
                for f in frames:
                    out_s[round(f.frame_time_s, 6)] = time.monotonic()  # the frame leaves the host API
                    yield f

            capture = Capture(ids, RATE_HZ, skeleton=skeleton, mapping=mapping, calibration=calibration,
                              meters_per_unit=meters_per_unit(skeleton))
            capture.plugins = runner  # the engine poses every frame and hands it to the timed runner
            gc.callbacks.append(gc_timer)
            for frame in stamped():
                capture.feed([frame])
                if len(seen) < 400:
                    seen.append(frame)
                if not baseline.is_alive() and sender.sent:
                    baseline.start()
            gc.callbacks.remove(gc_timer)
            stop.set()
            baseline.join()
            runner.close()
            link = net.stop().as_dict()
            time.sleep(0.2)
            raw.sendto(b"STOP", ("127.0.0.1", port))
    lines = receiver.communicate(timeout=30)[0].splitlines()
    vmc_s, raw_s, recv_s = [], [], {}
    for line in lines:
        t_text, hex_data = line.split(b" ")
        t, data = float(t_text), bytes.fromhex(hex_data.decode())
        if data.startswith(b"RAW"):
            raw_s.append(t - struct.unpack("<d", data[3:11])[0])
            continue
        parsed = decode_datagram(data)
        if parsed is not None and parsed.time_s is not None:
            # T is float32 on the wire: match it to the nearest frame time
            key = min(out_s, key=lambda k: abs(k - parsed.time_s)) if out_s else None
            if key is not None and abs(key - parsed.time_s) < 1e-3:
                vmc_s.append(t - out_s[key])
                recv_s[key] = t
    vmc_ms, raw_ms = percentiles_ms(vmc_s), percentiles_ms(raw_s)
    keys = [k for k in recv_s if k in runner.submitted_s and k in sender.taken_s and k in sender.sent_s]
    stages = {"pose (capture thread)": [runner.submitted_s[k] - out_s[k] for k in keys],
              "hand-off to the plugin thread": [sender.taken_s[k] - runner.submitted_s[k] for k in keys],
              "encode + sendto": [sender.sent_s[k] - sender.taken_s[k] for k in keys],
              "UDP to the receiver process": [recv_s[k] - sender.sent_s[k] for k in keys]}
    stages_ms = {name: percentiles_ms(v) for name, v in stages.items()}
    work_ms = hot_work_ms(capture, seen, sender)
    result = {"devices": args.devices, "rate_hz": RATE_HZ, "seconds": args.seconds,
              "load_avg_1min": round(os.getloadavg()[0], 2), "frames_out": len(out_s), "bundles_received": len(vmc_s),
              "bundles_sent": sender.sent, "plugin_dropped": runner.dropped[sender.name],
              "link_latency_ms": link["latency_ms"], "vmc_added_ms": vmc_ms, "raw_udp_ms": raw_ms,
              "vmc_minus_raw_udp_ms": {k: round(vmc_ms[k] - raw_ms[k], 3) if vmc_ms[k] is not None and raw_ms[k]
                                       is not None else None for k in ("p50", "p99")},
              "ratio_vmc_to_raw_udp": {k: round(vmc_ms[k] / raw_ms[k], 2) if raw_ms[k] else None
                                       for k in ("p50", "p99")},
              "stages_ms": stages_ms, "hot_work_ms": work_ms,
              "gc_pauses": {"count": len(gc_pauses_s), "max_ms": round(max(gc_pauses_s, default=0.0) * 1e3, 3)},
              "goal_p99_ms": 1.0,
              "goal_met": vmc_ms["p99"] is not None and vmc_ms["p99"] <= 1.0}
    if args.json:
        print(json.dumps(result))
        return 0
    print_headline(args, RATE_HZ, result["load_avg_1min"], f"{len(out_s)} frames out of the API, {len(vmc_s)} bundles "
                   f"received ({sender.sent} sent, {result['plugin_dropped']} dropped by the plugin queue)")
    print_latencies([("link: sample -> frame out of the API", link["latency_ms"]),
                     ("VMC: frame out of the API -> bundle received", vmc_ms),
                     ("baseline: raw UDP datagram, one way", raw_ms),
                     ("VMC - baseline (percentile by percentile)", result["vmc_minus_raw_udp_ms"])], 46)
    print("  of which")
    print_latencies(list(stages_ms.items()), 42, header=False, indent="    ")
    print("  work per frame (hot loop after the run)")
    print_latencies(list(work_ms.items()), 42, header=False, indent="    ")
    print(f"garbage collections during the run: {result['gc_pauses']['count']}, longest "
          f"{result['gc_pauses']['max_ms']:.3f} ms")
    print_verdict("VMC / raw UDP", result["ratio_vmc_to_raw_udp"], "VMC p99 <= 1 ms", result["goal_met"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
