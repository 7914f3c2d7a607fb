"""How long ``orient2 devices`` takes to read every device's status and configuration (issue 11, gap 2).

The emulated basestation (real time, on a pty, firmware devices driven by a clip) serves N devices; after one
discovery, the host reads each device's status and every configuration value:

- baseline: one request per value, one at a time (what ``orient2 devices`` did: ``get_config`` per key);
- batched: ``Network.statuses`` + ``Network.configs`` (several keys per ConfigGet, a device answering as many
  values as fit one radio packet) with 1, 2 and 4 requests in flight (``network.MAX_OUTSTANDING``).

Goal: 15 devices listed in well under 1 s (batched, the default window). Prints a table (``--json``: one object).

    .venv/bin/python bench/device_listing.py [--devices 15] [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from orient2_core.host import network
from orient2_core.host.network import CONFIG_KEYS, Network
from orient2_core.link.basestation import Basestation, simulated_network

CLIP = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"


def one_at_a_time(net: Network, devices: list[int]) -> dict:
    out = {}
    for d in devices:
        net.status(d)
        keys = [k for k in str(net.get_config(d, CONFIG_KEYS)).split(",") if k]
        out[d] = {k: net.get_config(d, k) for k in keys}
    return out


def batched(net: Network, devices: list[int]) -> dict:
    net.statuses(devices)
    return net.configs(devices)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, default=15)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    default_window = network.MAX_OUTSTANDING
    rows = []
    with Basestation(simulated_network(args.devices, motion=CLIP, seed=2)) as station, \
            Network.open(station.path) as net:
        devices = [d.address for d in net.discover()]
        reference = one_at_a_time(net, devices)
        for name, fn, window in [("one request per value (baseline)", one_at_a_time, 1),
                                 ("batched, 1 in flight", batched, 1), ("batched, 2 in flight", batched, 2),
                                 ("batched, 4 in flight", batched, 4)]:
            network.MAX_OUTSTANDING = window
            times, packets = [], station.stats["host_packets"]
            for _ in range(args.repeats):
                t0 = time.monotonic()
                got = fn(net, devices)
                times.append(time.monotonic() - t0)
                assert got == reference, f"{name}: configuration differs"
            rows.append({"method": name, "window": window, "median_s": round(statistics.median(times), 3),
                         "requests_per_device": round((station.stats["host_packets"] - packets)
                                                      / args.repeats / len(devices), 1)})
        network.MAX_OUTSTANDING = default_window
        max_lag_ms = station.stats["max_lag_ms"]
    base = rows[0]["median_s"]
    for row in rows:
        row["ratio_to_baseline"] = round(row["median_s"] / base, 3)
    result = {"devices": len(devices), "keys_per_device": len(next(iter(reference.values()))),
              "default_window": default_window, "emulator_max_lag_ms": max_lag_ms, "rows": rows}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{len(devices)} firmware devices, {result['keys_per_device']} config keys each, status + every value "
          f"(median of {args.repeats}; emulator lag up to {max_lag_ms} ms)")
    print(f"{'method':<34} {'time':>8} {'ratio':>6} {'requests/device':>16}")
    for row in rows:
        print(f"{row['method']:<34} {row['median_s']:>7.3f}s {row['ratio_to_baseline']:>6.2f} "
              f"{row['requests_per_device']:>16}")
    default = next(r for r in rows[1:] if r["window"] == default_window)
    print(f"goal: {len(devices)} devices listed in well under 1 s: {default['median_s']:.3f} s "
          f"({'met' if default['median_s'] < 1.0 else 'NOT met'})")


if __name__ == "__main__":
    main()
