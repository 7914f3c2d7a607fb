"""A second command on a busy port: how long ``orient2 devices`` takes to be refused while ``orient2 stream`` holds
the port, on an idle machine and beside CPU-burning processes (issue 11: refused in < 3 s, in one line, the
running capture losing nothing).

A 6-device emulator on a pty, a running ``orient2 stream``, then ``--repeats`` refusals with no burner (the
baseline) and with ``--burners`` burners; the table gives median / max and their ratio to the baseline.

    .venv/bin/python bench/busy_refusal.py [--burners 10] [--repeats 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import REPO, emulator


def refusals(port: str, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "orient2_core.cli", "devices", "--port", port], cwd=REPO,
                              capture_output=True, text=True, stdin=subprocess.DEVNULL)
        times.append(time.monotonic() - t0)
        lines = done.stderr.strip().splitlines()
        if done.returncode != 1 or len(lines) != 1 or "busy" not in lines[0]:
            raise SystemExit(f"not refused in one line: rc {done.returncode}, {done.stderr!r}")
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--burners", type=int, default=10, help="CPU-burning processes beside the loaded run")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with emulator(6) as station:
        stream = subprocess.Popen([sys.executable, "-m", "orient2_core.cli", "stream", "--port", station.path,
                                   "--seconds", "600", "--quiet"], cwd=REPO, stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            time.sleep(3.0)  # discovered, started, streaming
            quiet = refusals(station.path, args.repeats)
            burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burners)]
            try:
                time.sleep(0.5)
                loaded = refusals(station.path, args.repeats)
                load = os.getloadavg()[0]
            finally:
                for b in burners:
                    b.kill()
            if stream.poll() is not None:
                raise SystemExit(f"the running stream ended: {stream.stderr.read()[-300:]}")
        finally:
            stream.terminate()
            stream.wait(timeout=10)
    rows = {"idle (baseline)": quiet, f"{args.burners} burners": loaded}
    result = {name: {"median_s": round(statistics.median(t), 3), "max_s": round(max(t), 3)} for name, t in rows.items()}
    result["load_avg_1min"] = round(load, 2)
    result["goal_met"] = max(loaded) < 3.0
    if args.json:
        print(json.dumps(result))
        return 0
    base = statistics.median(quiet)
    print(f"orient2 devices on a busy port, {args.repeats} refusals each (load {load:.1f} with the burners)")
    print(f"{'':<20}{'median':>9}{'max':>9}{'x idle':>8}")
    for name, t in rows.items():
        print(f"{name:<20}{statistics.median(t):>8.3f}s{max(t):>8.3f}s{statistics.median(t) / base:>8.1f}")
    print(f"goal: refused in < 3 s: {'met' if result['goal_met'] else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
