"""What the live benches share: the emulated basestation as a subprocess on a pty, a loop paced at the frame rate
(for the raw baselines), their common options and their latency tables.

Bench scripts run as ``python bench/<name>.py``, so this folder is first on ``sys.path`` and they import it as
``_common`` (tests that import a bench put ``bench/`` on the path the same way).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Emulator:
    """A running ``orient2 basestation --simulate N``: ``path`` its pty; ``last_line`` its last stderr line (its
    own summary), once it has ended."""

    path: str
    last_line: str = ""


#: The emulator's niceness: it stands in for basestation and devices, hardware that takes no CPU from the host
#: being measured, so on a 2-core machine it must not delay the host's threads (it keeps real time at any priority:
#: it simulates 15 devices several times faster than real time).
EMULATOR_NICE = 10


@contextlib.contextmanager
def emulator(n_devices: int) -> Iterator[Emulator]:
    """Start the emulated basestation with ``n_devices`` simulated devices in a subprocess (at ``EMULATOR_NICE``);
    stop it on exit."""
    proc = subprocess.Popen([sys.executable, "-m", "orient2_core.cli", "basestation", "--simulate", str(n_devices)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, preexec_fn=lambda: os.nice(EMULATOR_NICE))
    emu = Emulator("")
    try:
        emu.path = proc.stdout.readline().strip()
        yield emu
    finally:
        proc.terminate()
        err = proc.communicate(timeout=10)[1].strip()
        emu.last_line = err.splitlines()[-1] if err else ""


def paced(rate_hz: float, stop: threading.Event) -> Iterator[None]:
    """Yield once every frame period (on ``time.monotonic``, without drift) until ``stop`` is set."""
    t_next = time.monotonic()
    while not stop.is_set():
        t_next += 1.0 / rate_hz
        time.sleep(max(0.0, t_next - time.monotonic()))
        yield


def live_options(description: str) -> argparse.Namespace:
    """The live benches' options: ``--devices`` (15), ``--seconds`` (20), ``--json``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--devices", type=int, default=15)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--json", action="store_true")
    return parser.parse_args()


def print_headline(args: argparse.Namespace, rate_hz: float, load: float, detail: str) -> None:
    """The first line of a latency table: what ran, for how long, under what load, then ``detail``."""
    print(f"{args.devices} devices at {rate_hz:g} Hz for {args.seconds:g} s, load {load:.2f}: {detail}")


def print_latencies(rows: Sequence[tuple[str, dict[str, float | None]]], width: int, *, header: bool = True,
                    indent: str = "") -> None:
    """A table of p50 / p99 / max in ms, one row per ``(name, percentiles)``; a missing figure shows as ``-``."""
    if header:
        print(f"{indent}{'latency (ms)':<{width}}{'p50':>9}{'p99':>9}{'max':>9}")
    for name, v in rows:
        cells = "".join(f"{'-':>9}" if v.get(k) is None else f"{v[k]:>9.3f}" for k in ("p50", "p99", "max"))
        print(f"{indent}{name:<{width}}{cells}")


def print_verdict(label: str, ratio: dict[str, float | None], goal: str, met: bool) -> None:
    """The closing line of a latency bench: the p50/p99 ratios to its baseline and whether the goal is met."""
    print(f"{label}: p50 {ratio['p50']}x, p99 {ratio['p99']}x; goal {goal}: {'met' if met else 'NOT met'}")
