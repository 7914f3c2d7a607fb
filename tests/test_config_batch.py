"""Listing devices fast: one ConfigGet asks for several keys and the device answers as many values as fit one radio
packet (docs/protocol.md, Payloads), so ``orient2 devices`` costs a few radio exchanges per device instead of one per
value; lost or corrupted answers are still retried (through the noisy-line pty too)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from test_basestation import REPO
from test_noisy_line import NoisyLine

from orient2_core.host.network import CONFIG_KEYS, Network
from orient2_core.link import protocol as P
from orient2_core.link.basestation import Basestation, simulated_network
from orient2_core.link.mac import FrameReport

CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"


def test_one_key_is_encoded_as_before_and_several_round_trip():
    assert P.ConfigGet("device_id").pack() == b"\x09device_id"  # a single key: the same bytes as ever
    assert P.ConfigValue("k", 3).pack() == b"\x01ki" + (3).to_bytes(8, "little")
    many = P.ConfigGet("rate_hz", ("device_id", "name"))
    assert many.pack() == b"\x07rate_hz\x09device_id\x04name"
    values = P.ConfigValue.of([("a", True), ("b", -5), ("c", 2.5), ("d", "text"), ("e", b"\x00\xff")])
    for payload in (many, values):
        assert P.decode(P.encode(P.Packet(payload, src=1, dst=0, seq=9))).payload == payload
    assert values.items[3] == ("d", "text")
    body = values.pack()
    for cut in (1, 5, len(body) - 1):  # a truncated pair is refused, never read as a shorter answer
        with pytest.raises(P.ProtocolError):
            P.ConfigValue.unpack(P.ConfigValue.TYPE, body[:-cut])


def _device_answers(net, address: int, keys: tuple[str, ...], seq: int) -> P.Packet:
    net.send(P.Packet(P.ConfigGet(keys[0], keys[1:]), src=0, dst=address, seq=seq))
    events = net.run_until(net.now + 0.5)
    return next(e.packet for e in events if not isinstance(e, FrameReport) and e.packet.seq == seq)


def test_a_device_answers_as_many_values_as_fit_one_radio_packet_and_refuses_an_unknown_key():
    net = simulated_network(1, motion=CLIP)
    source = net.devices[1].source
    keys = tuple(str(source.config_get(CONFIG_KEYS)).split(","))
    answer = _device_answers(net, 1, keys, 1)
    items = answer.payload.items
    assert 1 < len(items) < len(keys)  # 14 values do not fit one packet: the first ones in order do
    assert [k for k, _ in items] == list(keys[: len(items)])
    assert all(v == source.config_get(k) for k, v in items)
    assert P.encoded_size(answer) <= net.devices[1].radio.phy.max_packet_bytes
    refused = _device_answers(net, 1, ("rate_hz", "no_such_key"), 2).payload
    assert isinstance(refused, P.Nack) and "no_such_key" in refused.reason


def test_configs_of_every_device_in_four_exchanges_each_on_the_pty():
    net = simulated_network(3, motion=CLIP, seed=4)
    sources = {a: mac.source for a, mac in net.devices.items()}
    with Basestation(net) as station, Network.open(station.path) as link:
        devices = [d.address for d in link.discover()]
        before = station.stats["host_packets"]
        statuses = link.statuses(devices)
        configs = link.configs(devices)
        per_device = (station.stats["host_packets"] - before) / len(devices)
    assert devices == [1, 2, 3] and sorted(statuses) == devices
    for a in devices:
        keys = str(sources[a].config_get(CONFIG_KEYS)).split(",")
        assert list(configs[a]) == keys and len(keys) == 14
        assert configs[a] == {k: sources[a].config_get(k) for k in keys}
    assert per_device == 4  # status, key list, two batches of values (was 16: one request per value)


def test_configs_survive_the_noisy_line():
    with Basestation(simulated_network(6, seed=21)) as station:
        line = NoisyLine(station.path, seed=8)
        try:
            with Network.open(line.path) as link:
                devices = [d.address for d in link.discover()]
                want = {a: {"rate_hz": 64, "device_id": a} for a in devices}
                for _ in range(10):
                    assert link.configs(devices) == want
                    assert sorted(link.statuses(devices)) == devices
            assert line.bursts >= 4  # noise hit while the answers came
        finally:
            line.close()
    assert devices == [1, 2, 3, 4, 5, 6]


def test_orient2_devices_lists_every_configuration_value():
    with Basestation(simulated_network(4, motion=CLIP, seed=3)) as station:
        run = subprocess.run([sys.executable, "-m", "orient2_core.cli", "devices", "--port", station.path],
                             cwd=REPO, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
        sources = {a: mac.source for a, mac in station.net.devices.items()}
    assert run.returncode == 0, run.stderr
    rows = run.stdout.strip().splitlines()[1:]
    assert [int(r.split()[0]) for r in rows] == [1, 2, 3, 4]
    for row in rows:
        a = int(row.split()[0])
        assert f"device_id={a}" in row and "sample_rate_hz=256" in row
        assert np.sum([f" {k}=" in row for k in str(sources[a].config_get(CONFIG_KEYS)).split(",")]) == 14
