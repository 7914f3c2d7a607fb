"""Live link latency: the emulated basestation on a pty, the host API through pyserial, 15 devices at 64 Hz.

Latency is the host API's own figure (``network`` docstring): frame start on the basestation's capture clock (the
devices sample within the sync's 0.5 ms airtime after it) → the frame handed out of the API, with the capture clock
mapped onto the host's at start. Compared, in the same run, with

- the **TDMA floor**: when the frame's last slot closes after the frame start (``mac.FrameLayout``), the least any
  host could see;
- a **raw pty baseline**: a thread writing a frame-sized, time-stamped blob every frame period into a pty and a
  pyserial reader timing its arrival — what this machine's scheduler and tty layer alone add, right now.

"ours − floor" against the baseline says how much the emulator and the host API add beyond the unavoidable wait
for the slots and the OS's own transport noise. Goal: p99 ≤ one TDMA frame + 2 ms.

    .venv/bin/python bench/link_latency.py [--devices 15] [--seconds 20] [--json]
"""

from __future__ import annotations

import json
import os
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np
import serial

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import emulator, live_options, paced, print_headline, print_latencies, print_verdict

from orient2_core.host.network import Network, percentiles_ms
from orient2_core.link import mac
from orient2_core.link.basestation import open_pty
from orient2_core.link.radio import PhyConfig

RATE_HZ = 64.0


def raw_pty_baseline(seconds: float, size_bytes: int) -> dict[str, float]:
    """One-way latency of frame-sized writes into a pty, read with pyserial, paced at the frame rate."""
    master, slave, path = open_pty()
    port = serial.Serial(path, timeout=0.05)
    stop = threading.Event()
    pad = b"\x55" * (size_bytes - 8)

    def writer() -> None:
        for _ in paced(RATE_HZ, stop):
            try:
                os.write(master, struct.pack("<d", time.monotonic()) + pad)
            except BlockingIOError:
                pass

    thread = threading.Thread(target=writer, daemon=True)
    thread.start()
    latencies, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        blob = port.read(size_bytes)
        if len(blob) == size_bytes:
            latencies.append(time.monotonic() - struct.unpack("<d", blob[:8])[0])
    stop.set()
    thread.join()
    port.close()
    os.close(master)
    os.close(slave)
    return percentiles_ms(np.asarray(latencies))


def live(n_devices: int, seconds: float) -> dict:
    with emulator(n_devices) as emu, Network.open(emu.path) as net:
        ids = [d.address for d in net.discover()]
        net.start(ids, rate_hz=RATE_HZ)
        frames = sum(1 for _ in net.frames(seconds=seconds))
        stats = net.stop().as_dict()
    stats["frames_seen"] = frames
    stats["emulator"] = emu.last_line
    return stats


def main() -> int:
    args = live_options(__doc__.splitlines()[0])

    layout = mac.FrameLayout.build(RATE_HZ, args.devices, PhyConfig(), mac.TdmaConfig())
    floor_ms = round(layout.end_s * 1e3, 3)
    frame_bytes = 10 + 13 * args.devices + 8  # a Frame packet on the serial line, roughly
    baseline = raw_pty_baseline(min(args.seconds, 10.0), frame_bytes)
    ours = live(args.devices, args.seconds)
    lat = ours["latency_ms"]
    over = {k: round(lat[k] - floor_ms, 3) for k in ("p50", "p99", "max")}
    goal_ms = 1e3 / RATE_HZ + 2.0
    result = {
        "devices": args.devices, "rate_hz": RATE_HZ, "seconds": args.seconds, "load_avg_1min": os.getloadavg()[0],
        "tdma_floor_ms": floor_ms, "raw_pty_ms": baseline, "ours_ms": lat, "ours_minus_floor_ms": over,
        "ratio_over_floor_to_raw_pty": {k: round(over[k] / baseline[k], 2) if baseline[k] > 0 else None
                                        for k in ("p50", "p99")},
        "goal_p99_ms": goal_ms, "goal_met": lat["p99"] <= goal_ms,
        "frames_received": ours["frames_received"], "frames_expected": ours["frames_expected"],
        "loss_fraction": ours["loss_fraction"], "clock_sync_rtt_ms": ours["clock_sync_rtt_ms"],
        "emulator": ours["emulator"],
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print_headline(args, RATE_HZ, result["load_avg_1min"], f"{ours['frames_received']}/{ours['frames_expected']} "
                   f"frames, loss {ours['loss_fraction']:.3%}, clock-sync round trip {ours['clock_sync_rtt_ms']} ms")
    print_latencies([("TDMA floor (last slot closes)", {"p50": floor_ms, "p99": floor_ms, "max": floor_ms}),
                     ("baseline: raw pty + pyserial, one way", baseline),
                     ("ours: sample -> frame out of the API", lat),
                     ("ours - floor", over)], 40)
    print_verdict("(ours - floor) / raw pty", result["ratio_over_floor_to_raw_pty"], f"p99 <= {goal_ms:.3f} ms",
                  result["goal_met"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
