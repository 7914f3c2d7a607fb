"""VMC out and in on real loopback UDP sockets: what receivers parse (EVMC4U: a string and 7 float32 per bone), the
round trip orient2 → VMC → orient2, bundles at the capture rate, takes recorded from a VMC source baked to BVH/USD,
a stopped receiver and a garbage flood costing the capture nothing, and a fuzzed decoder."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pythonosc import osc_packet

from orient2_core.body.bake import bake
from orient2_core.body.stance import stance_pose
from orient2_core.body.take import read_take
from orient2_core.cli import main
from orient2_core.formats.bvh import read_bvh
from orient2_core.formats.exporters import read_animation, write_animation
from orient2_core.host import vmc
from orient2_core.host.capture import Capture, record
from orient2_core.host.plugins import LineLog, PluginRunner, PosedFrame
from orient2_core.host.source import open_source
from orient2_core.model import frames, quat
from orient2_core.model.skeleton import Animation

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO / "examples" / "data" / "cmu_02_01.bvh"
RATE_HZ = 64.0


@pytest.fixture(scope="module")
def clip() -> Animation:
    return read_bvh(CLIP).resampled(RATE_HZ)


def _posed(anim: Animation, k: int, time_s: float | None = None, mpu: float = 0.05) -> PosedFrame:
    n = len(anim.skeleton)
    return PosedFrame(k / anim.rate_hz if time_s is None else time_s, time.monotonic(), anim.skeleton,
                      anim.rotations[k], anim.translations[k, 0], np.zeros(n, bool), mpu)


def _stream(anim: Animation, port: int, *, hold_s: float = 0.0, frames_out: int | None = None,
            stop: threading.Event | None = None) -> threading.Thread:
    """A paced VMC performer: the clip's first frame held for ``hold_s``, then the clip, one bundle per frame at
    its rate, through a PluginRunner like the capture drives it."""
    def run() -> None:
        runner = PluginRunner([vmc.VmcSender("127.0.0.1", port)], max_queued=64)
        n_hold = round(hold_s * anim.rate_hz)
        total = n_hold + anim.n_frames if frames_out is None else frames_out
        t0 = time.perf_counter()
        for i in range(total):
            if stop is not None and stop.is_set():
                break
            k = min(max(i - n_hold, 0), anim.n_frames - 1)
            runner.submit(_posed(anim, k, time_s=i / anim.rate_hz))
            time.sleep(max(0.0, t0 + (i + 1) / anim.rate_hz - time.perf_counter()))
        runner.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_unity_axes_are_the_y_up_mirror(clip):
    s = frames.UNITY_FROM_YUP_MATRIX
    assert np.isclose(np.linalg.det(s), -1.0)  # left-handed from right-handed: a mirror, not a rotation
    q = quat.normalize(np.random.default_rng(1).normal(size=(50, 4)))
    np.testing.assert_allclose(quat.to_matrix(frames.unity_from_yup_quats(q)), s @ quat.to_matrix(q) @ s, atol=1e-12)
    # the subject's left (+X in our Y-up) is the avatar's left (-X in Unity, whose +X is the avatar's right)
    bones = vmc.humanoid_bones(clip.skeleton)
    left = clip.skeleton.rest_positions()[bones["LeftUpperArm"]]
    assert left[0] > 0 and frames.unity_from_yup_vectors(left)[0] < 0


def test_humanoid_bones_of_the_shipped_clip_cover_the_core_set(clip):
    bones = vmc.humanoid_bones(clip.skeleton)
    assert set(vmc.CORE_BONES) <= set(bones)
    names = {b: clip.skeleton.names[j] for b, j in bones.items()}
    assert names["Hips"] == "Hips" and names["LeftUpperArm"] == "LeftArm" and names["LeftLowerLeg"] == "LeftLeg"
    assert names["Spine"] == "LowerBack" and names["Chest"] == "Spine1" and names["Neck"] == "Neck"
    assert vmc.DEVICE_IDS["Hips"] == 1 and vmc.DEVICE_IDS["UpperChest"] == 55 and len(vmc.HUMAN_BODY_BONES) == 55


def test_bundle_is_what_evmc4u_parses(clip):
    """EVMC4U (ExternalReceiver.cs) accepts Bone/Pos only as a string then 7 floats (C# float: OSC 'f'), Root/Pos
    likewise, OK as an int and T as a float; one bundle per frame."""
    data = vmc.encode_frame(_posed(clip, 40))
    assert data.startswith(b"#bundle\x00")
    messages = [m.message for m in osc_packet.OscPacket(data).messages]
    assert [m.address for m in messages[:3]] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    assert messages[0].params == [1] and messages[1].params == [pytest.approx(40 / RATE_HZ)]
    bones = [m for m in messages if m.address == "/VMC/Ext/Bone/Pos"]
    assert set(vmc.CORE_BONES) <= {m.params[0] for m in bones}
    for m in messages[2:]:
        assert m.dgram.count(b",sfffffff\x00") == 1  # the type tags: string + 7 float32, nothing else
        assert isinstance(m.params[0], str) and all(isinstance(v, float) for v in m.params[1:])
        assert len(m.params) == 8 and np.isclose(np.linalg.norm(m.params[4:8]), 1.0, atol=1e-6)
    assert messages[2].params[0] == "root"


def test_round_trip_on_loopback_reproduces_rotations_and_root_at_the_capture_rate(clip):
    with vmc.VmcSource.open("vmc://127.0.0.1:0") as source:
        sender = _stream(clip, source.port, frames_out=10)
        devices = source.discover(window_ms=100)
        sender.join()
        ids = [d.address for d in devices]
        assert {vmc.DEVICE_IDS[b] for b in vmc.CORE_BONES} <= set(ids)
        source.start(ids, rate_hz=RATE_HZ)
        n_out = 128  # 2 s
        _stream(clip, source.port, frames_out=n_out).join()
        got = list(source.frames(seconds=0.2))
        stats = source.stop()
    assert len(got) == n_out and stats.frames_received == n_out and stats.loss_fraction == 0.0
    arrival = np.array([f.host_time_s for f in got])
    assert (len(got) - 1) / (arrival[-1] - arrival[0]) >= 55.0  # bundles at the capture rate
    pos, rot = clip.forward_kinematics()
    bones = vmc.humanoid_bones(clip.skeleton)
    names = [vmc.HUMAN_BODY_BONES[d - 1] for d in ids]
    worst_deg, worst_local_deg, worst_root_m = 0.0, 0.0, 0.0
    for f in got:
        k = round(float(f.sample_time_s[0]) * RATE_HZ)  # the sender's /VMC/Ext/T says which clip frame
        assert not f.missing and np.allclose(np.linalg.norm(f.quat, axis=1), 1.0)
        world = quat.multiply(frames.YUP_FROM_NED, f.quat)  # device orientations back to the skeleton's axes
        for i, b in enumerate(names):
            worst_deg = max(worst_deg, float(np.degrees(quat.angle_between(world[i], rot[k, bones[b]]))))
            parent = vmc.HUMANOID_PARENT[b]
            if parent in bones and clip.skeleton.parents[bones[b]] == bones[parent]:  # a joint's own local rotation
                local = quat.multiply(quat.conjugate(world[names.index(parent)]), world[i])
                worst_local_deg = max(worst_local_deg, float(np.degrees(quat.angle_between(
                    local, clip.rotations[k, bones[b]]))))
        worst_root_m = max(worst_root_m, float(np.linalg.norm(f.root_pos_m - pos[k, bones["Hips"]] * 0.05)))
    assert worst_deg < 0.5 and worst_local_deg < 0.5 and worst_root_m < 1e-3


def _record(source, path, skeleton, mapping, *, stance_s, stance=None, plugins=()):
    """A take from ``source`` through the capture engine, until the sender goes quiet for 0.5 s."""
    capture = Capture(sorted(mapping.device_ids), RATE_HZ, skeleton=skeleton, mapping=mapping, stance=stance,
                      plugins=plugins)
    try:
        return record(source, capture, path, stance_s=stance_s, seconds=None, timeout_s=0.5)
    finally:
        capture.close()


def test_take_recorded_from_a_vmc_source_bakes_to_bvh_and_usd(clip, tmp_path):
    short = clip.select_frames(slice(0, 96))
    with open_source("vmc://127.0.0.1:0", timeout_s=2.0) as source:
        sender = _stream(short, source.port, hold_s=1.5)
        mapping = vmc.vmc_mapping(short.skeleton)
        summary = _record(source, tmp_path / "vmc.take", short.skeleton, mapping, stance_s=1.0,
                          stance=stance_pose(short.skeleton, short, 0))
        sender.join()
    take = read_take(tmp_path / "vmc.take")
    assert summary.frames >= 96 + 60 and take.mapping == mapping and len(take.calibrations) == 1
    assert take.link_stats and take.link_stats[-1]["loss_fraction"] == 0.0
    baked = bake(take).animation
    _, rot = baked.forward_kinematics()
    _, ref = short.forward_kinematics()
    offset = take.frame_time_s - take.sample_time_s[:, 0]  # capture clock - sender clock (constant here)
    t_out = take.marks["capture_start"] + np.arange(baked.n_frames) / RATE_HZ
    k = np.round((t_out - np.median(offset)) * RATE_HZ).astype(int) - round(1.5 * RATE_HZ)
    ok = (k >= 0) & (k < short.n_frames)
    joints = mapping.joint_indices(short.skeleton)
    err = np.degrees(quat.angle_between(rot[ok][:, joints], ref[k[ok]][:, joints]))
    assert ok.sum() >= 40 and err.max() < 0.5
    for suffix in (".bvh", ".usda"):
        write_animation(baked, tmp_path / f"vmc{suffix}")
        back = read_animation(tmp_path / f"vmc{suffix}")
        assert back.n_frames == baked.n_frames and back.skeleton.names == short.skeleton.names
        _, rot_back = back.forward_kinematics()
        assert np.degrees(quat.angle_between(rot_back[:, joints], rot[:, joints])).max() < 0.1


_FLOOD = r"""
import socket, sys, time
import numpy as np
from pythonosc import osc_message_builder
port, good = int(sys.argv[1]), bytes.fromhex(sys.argv[2])
rng = np.random.default_rng(5)
junk = [rng.bytes(int(n)) for n in rng.integers(0, 1500, 200)]
junk += [rng.bytes(int(n) * 4) for n in rng.integers(1, 300, 100)]  # aligned random bytes
junk += [good[:n] for n in rng.integers(1, len(good), 100)]  # truncated bundles
junk += [b"#bundle\x00" + rng.bytes(200), b"", b"\x00" * 9000, good[:16] + b"\x7f\xff\xff\xfc" + good[20:]]
for args in (["Hips", float("nan"), 1.0, 1.0, 0.0, 0.0, 0.0, 1.0], ["Hips", 1, 2, 3],
             ["Hips", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], ["NoSuchBone", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]):
    m = osc_message_builder.OscMessageBuilder("/VMC/Ext/Bone/Pos")
    for v in args:
        m.add_arg(v)
    junk.append(m.build().dgram)
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
print("ready", flush=True)
end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < end:
    for i in range(0, len(junk), 100):
        for d in junk[i:i + 100]:
            s.sendto(d, ("127.0.0.1", port))
        time.sleep(0.02)
"""


def test_a_flood_of_garbage_costs_the_capture_nothing(clip):
    """Another process floods the VMC port (random bytes, truncated and broken bundles, NaNs, wrong types,
    unknown bones; ~5,000 datagrams/s, 80 per bundle) while a performer streams: every bundle still becomes a frame."""
    good = vmc.encode_frame(_posed(clip, 3, time_s=1000.0))  # cut into junk; whole bones in it are valid OSC
    with vmc.VmcSource.open("vmc://127.0.0.1:0") as source:
        source.start([vmc.DEVICE_IDS[b] for b in vmc.CORE_BONES], rate_hz=RATE_HZ)
        flooder = subprocess.Popen([sys.executable, "-c", _FLOOD, str(source.port), good.hex(), "2.5"],
                                   stdout=subprocess.PIPE, text=True)
        assert flooder.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        _stream(clip, source.port, frames_out=96).join()
        assert flooder.wait(timeout=10) == 0
        got = [f for f in source.frames(seconds=0.2) if f.received and np.nanmax(f.sample_time_s, initial=0) < 100]
        counters = dict(source.counters)
        stats = source.stats()
    assert len(got) == 96 and all(not f.missing for f in got)
    assert all(np.allclose(np.linalg.norm(f.quat, axis=1), 1.0) for f in got)
    assert counters["malformed_datagrams"] > 2000 and counters["bad_messages"] > 20
    assert counters["unknown_bones"] > 10 and stats.frames_received >= 96  # (cut bundles with whole bones count)


def test_a_receiver_that_stops_costs_the_capture_nothing(clip, tmp_path):
    """VMC out to a receiver that goes away mid-capture (its port then refuses): every frame still reaches the
    take, in time."""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    port = receiver.getsockname()[1]
    sender = vmc.VmcSender("127.0.0.1", port)
    short = clip.select_frames(slice(0, 96))
    with vmc.VmcSource.open("vmc://127.0.0.1:0", timeout_s=1.0) as source:
        feeder = _stream(short, source.port, hold_s=1.0)
        mapping = vmc.vmc_mapping(short.skeleton)
        heard = []

        def receive_then_stop() -> None:
            receiver.settimeout(0.1)
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                with contextlib.suppress(TimeoutError):
                    heard.append(receiver.recv(65536))
            receiver.close()  # the receiver quits mid-capture

        closer = threading.Thread(target=receive_then_stop)
        closer.start()
        summary = _record(source, tmp_path / "t.take", short.skeleton, mapping, stance_s=0.5, plugins=[sender])
        feeder.join()
    assert summary.plugins[sender.name]["handled"] > 40 and "error" not in summary.plugins[sender.name]
    closer.join()
    assert len(heard) > 10 and summary.plugins[sender.name]["handled"] > len(heard) + 20  # sent on after it quit
    take = read_take(tmp_path / "t.take")
    # every bundle the performer sent after discovery is in the take (none lost, none late)
    assert take.n_frames == summary.frames == summary.link["frames_received"] >= 96 + 32
    assert summary.loss_fraction == 0.0 and summary.link["frames_expected"] == summary.frames


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_decoder_never_raises_on_random_bytes(data):
    parsed = vmc.decode_datagram(data)
    assert parsed is None or isinstance(parsed, vmc.VmcBones)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_decoder_never_raises_on_mutated_bundles(data):
    good = bytearray(vmc.encode_frame(_posed(read_bvh(CLIP), 7)))
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(good) - 1))
        good[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(good)))
    parsed = vmc.decode_datagram(bytes(good[:cut]))
    if parsed is not None:
        for p, q in parsed.bones.values():
            assert np.all(np.isfinite(p)) and np.isclose(np.linalg.norm(q), 1.0)
        world = vmc.world_from_locals(parsed.bones, parsed.root)
        assert all(np.all(np.isfinite(w[0])) for w in world.values())


def test_line_log_writes_one_json_line_per_frame(clip, tmp_path):
    log = LineLog(tmp_path / "live.jsonl")
    runner = PluginRunner([log], max_queued=100)
    for k in range(20):
        runner.submit(_posed(clip, k))
    runner.close()
    lines = [json.loads(x) for x in (tmp_path / "live.jsonl").read_text().splitlines()]
    assert len(lines) == 20 and lines[0]["joints"] == list(clip.skeleton.names) and "joints" not in lines[1]
    np.testing.assert_allclose(lines[5]["q"], clip.rotations[5], atol=1e-6)
    np.testing.assert_allclose(lines[5]["root"], clip.translations[5, 0], atol=1e-6)


def test_cli_simulate_streams_vmc_and_record_reads_vmc(tmp_path, capsys):
    short = read_bvh(CLIP).select_frames(slice(0, 60))
    write_animation(short, tmp_path / "short.bvh")
    with vmc.VmcSource.open("vmc://127.0.0.1:0") as receiver:
        receiver.start([vmc.DEVICE_IDS[b] for b in vmc.CORE_BONES])
        code = main(["simulate", "--bvh", str(tmp_path / "short.bvh"), "--out", str(tmp_path / "sim.take"),
                     "--stance", "0.5", "--quiet", "--vmc", f"127.0.0.1:{receiver.port}", "--log",
                     str(tmp_path / "sim.jsonl")])
        time.sleep(0.2)
        got = [f for f in receiver.frames(seconds=0.1) if f.received]  # bundles the plugin dropped show as lost
    assert code == 0
    logged = (tmp_path / "sim.jsonl").read_text().splitlines()
    assert len(logged) >= 30 and len(got) >= 0.9 * len(logged)  # unpaced: a few may be dropped, never blocked
    assert all(not f.missing for f in got)
    err = capsys.readouterr().err
    assert f"vmc:127.0.0.1:{receiver.port}:" in err and "frames sent" in err

    # and `orient2 record --port vmc://...` records a take from a VMC performer
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    anim = read_bvh(CLIP).resampled(RATE_HZ)
    feeder = _stream(anim, port, hold_s=1.5, frames_out=200)
    code = main(["record", "--port", f"vmc://127.0.0.1:{port}", "--skeleton", str(CLIP), "--out",
                 str(tmp_path / "rec.take"), "--stance", "0.5", "--seconds", "1.0", "--timeout", "1.0"])
    feeder.join()
    assert code == 0
    take = read_take(tmp_path / "rec.take")
    assert take.n_frames >= 90 and len(take.calibrations) == 1
    assert set(take.device_ids) >= {vmc.DEVICE_IDS[b] for b in vmc.CORE_BONES}


def test_bad_vmc_arguments_are_one_line_errors(capsys):
    assert main(["stream", "--port", "vmc://127.0.0.1:notaport", "--seconds", "1"]) == 1
    assert "not HOST:PORT" in capsys.readouterr().err
    assert main(["stream", "--port", "vmc://127.0.0.1:0", "--vmc", "127.0.0.1:39539", "--seconds", "1"]) == 1
    assert "give --skeleton" in capsys.readouterr().err


def test_the_reference_senders_layout_lone_root_ok_and_t_around_a_bones_bundle(clip):
    """SampleBonesSendBundle.cs (the spec's sample) sends Root/Pos alone, the bones as a bundle, then OK and T
    alone: the root still places the body and T still dates the frames."""
    from pythonosc import osc_bundle_builder, osc_message_builder

    def message(address, *args):
        m = osc_message_builder.OscMessageBuilder(address)
        for a in args:
            m.add_arg(a)
        return m.build()

    rot = quat.from_axis_angle([0, 1, 0], 0.4)  # the root turned 0.4 rad about Unity's up
    with vmc.VmcSource.open("vmc://127.0.0.1:0") as source, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
        source.start([vmc.DEVICE_IDS["Hips"], vmc.DEVICE_IDS["Spine"]])
        for k in range(20):
            root = message("/VMC/Ext/Root/Pos", "root", 1.0, 0.0, 2.0, *rot[1:], rot[0])
            bundle = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
            bundle.add_content(message("/VMC/Ext/Bone/Pos", "Hips", 0.0, 0.9, 0.0, 0.0, 0.0, 0.0, 1.0))
            bundle.add_content(message("/VMC/Ext/Bone/Pos", "Spine", 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0))
            for d in (root.dgram, bundle.build().dgram, message("/VMC/Ext/OK", 1).dgram,
                      message("/VMC/Ext/T", 10.0 + k / 60).dgram):
                out.sendto(d, ("127.0.0.1", source.port))
            time.sleep(1 / 60)
        got = list(source.frames(seconds=0.1))
    assert len(got) == 20 and all(not f.missing for f in got)
    np.testing.assert_allclose(got[-1].root_pos_m, [-1.0, 0.9, 2.0], atol=1e-6)  # Unity (1, 0.9, 2) in Y-up
    yaw = quat.multiply(frames.YUP_FROM_NED, got[-1].quat[0])
    assert np.degrees(quat.angle_between(yaw, frames.unity_from_yup_quats(rot))) < 1e-3
    np.testing.assert_allclose(got[-1].sample_time_s, 10.0 + 18 / 60, atol=1e-5)  # dated by the previous lone T
    assert np.allclose(np.diff([f.frame_time_s for f in got[1:]]), 1 / 60, atol=4e-3)


def test_cli_stream_relays_a_vmc_performer_through_calibration_to_a_vmc_receiver(tmp_path, capsys):
    """`orient2 stream --port vmc://... --skeleton clip --vmc ...`: VMC in, our mapping and stance calibration,
    VMC out — the receiver sees the performer's motion."""
    anim = read_bvh(CLIP).resampled(RATE_HZ)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with vmc.VmcSource.open("vmc://127.0.0.1:0") as receiver:
        receiver.start([vmc.DEVICE_IDS[b] for b in vmc.CORE_BONES])
        feeder = _stream(anim, port, hold_s=1.0, frames_out=200)
        code = main(["stream", "--port", f"vmc://127.0.0.1:{port}", "--skeleton", str(CLIP), "--stance", "0.5",
                     "--seconds", "2.0", "--quiet", "--json", "--vmc", f"127.0.0.1:{receiver.port}"])
        feeder.join()
        got = [f for f in receiver.frames(seconds=0.2) if f.received]
    assert code == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["loss_fraction"] == 0.0 and "calibrated 21 devices" in err
    assert len(got) >= 60 and all(not f.missing for f in got)
    _, rot = anim.forward_kinematics()
    bones = vmc.humanoid_bones(anim.skeleton)
    # the relayed stream moves like the performer: its left forearm's world rotation follows the clip's
    fore = [vmc.DEVICE_IDS["LeftLowerArm"] in f.devices for f in got]
    assert all(fore)
    i = got[0].devices.index(vmc.DEVICE_IDS["LeftLowerArm"])
    w = np.array([quat.multiply(frames.YUP_FROM_NED, f.quat[i]) for f in got])
    spread = np.degrees(quat.angle_between(w, w[:1])).max()
    clip_spread = np.degrees(quat.angle_between(rot[:, bones["LeftLowerArm"]], rot[:1, bones["LeftLowerArm"]])).max()
    assert spread > 0.3 * clip_spread > 1.0


def test_missing_bundles_are_lost_frames_in_the_radios_statistics(clip):
    """Bundles that never arrive (every 8th here) come out as lost frames at their place (all bones missing,
    ``received`` False), so frames_expected, loss_fraction and loss per device mean what they mean for the radio;
    frame times follow the sender's /VMC/Ext/T."""
    plan = vmc._SendPlan(clip.skeleton)
    with vmc.VmcSource.open("vmc://127.0.0.1:0") as source, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
        ids = [vmc.DEVICE_IDS[b] for b in vmc.CORE_BONES]
        source.start(ids)
        t0 = time.perf_counter()
        for k in range(96):
            if k % 8 != 7:
                out.sendto(vmc.encode_frame(_posed(clip, k), plan), ("127.0.0.1", source.port))
            time.sleep(max(0.0, t0 + (k + 1) / RATE_HZ - time.perf_counter()))
        got = list(source.frames(seconds=0.1))
        stats = source.stop()
    lost = [f.number for f in got if not f.received]
    assert len(got) == 95 and lost == [k for k in range(95) if k % 8 == 7]  # the 96th is lost at the end, unseen
    assert all(f.missing == f.devices for f in got if not f.received)
    assert stats.frames_expected == 95 and stats.frames_received == 84
    assert stats.loss_fraction == pytest.approx(11 / 95, abs=1e-6)
    assert all(v == pytest.approx(11 / 95, abs=1e-6) for v in stats.loss_per_device.values())
    assert stats.rate_hz == pytest.approx(RATE_HZ, rel=0.02)
    times = np.array([f.frame_time_s for f in got])
    np.testing.assert_allclose(np.diff(times), 1 / RATE_HZ, atol=1e-5)  # the sender's clock, gaps filled evenly


def test_bundles_held_up_by_a_stall_are_late_not_lost():
    """A sender or this reader held up for 1.2 s on a loaded machine, then the backlog read at once: every bundle
    keeps its place on the sender's clock (no lost frames made up); a sender clock that stays over 1 s behind
    arrival for over a second (it paused) is re-anchored, the pause then a gap of lost frames."""
    bones = {"Hips": (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))}

    def run(arrivals: list[float]) -> list:
        capture = vmc._VmcCapture((vmc.DEVICE_IDS["Hips"],), RATE_HZ)
        out = []
        for i, a in enumerate(arrivals):
            out += capture.frames_from(vmc.VmcBones(bones, None, i / RATE_HZ), capture.started_host_s + a)
        return out

    on_time = [i / RATE_HZ for i in range(200)]
    stalled = on_time[:64] + [2.2 + k * 1e-3 for k in range(64)] + on_time[128:]  # bundles 64-127 held up 1.2 s
    frames = run(stalled)
    assert len(frames) == 200 and all(f.received for f in frames)
    np.testing.assert_allclose(np.diff([f.frame_time_s for f in frames]), 1 / RATE_HZ, atol=1e-9)
    paused = on_time[:64] + [a + 5.0 for a in on_time[64:]]  # the sender's clock stood still for 5 s
    frames = run(paused)
    lost = sum(not f.received for f in frames)
    assert sum(f.received for f in frames) == 200 and lost == pytest.approx(5.0 * RATE_HZ, abs=2)
