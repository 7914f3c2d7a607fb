"""The simulated subject: a BVH clip worn by simulated Orient-2 devices, captured through the whole chain.

``orient2 simulate``, ``make demo`` and ``bench/e2e_fidelity.py`` run this: one :class:`firmware.Device` per mapped
segment (the auto-suggested 15-device layout by default; :func:`basestation.subject_devices`, the same devices
``orient2 basestation --motion`` serves), each strapped half-way along its segment with its own mounting rotation
(random, seeded: the stance calibration must find it), its sensors synthesised from the segment's motion
(:meth:`motion.MotionTrack.from_animation`: orientation *and* position, so the body's linear acceleration
disturbs the accelerometer), factory-calibrated, on the simulated radio (``mac.TdmaNetwork``, datasheet noise,
``loss`` per packet), behind the basestation emulator on a real pty, which serves from a process of its own
(``basestation.ForkedStation``: the link and the host run on different cores, as with hardware); the host side is
:func:`capture.record` (the capture engine) on :class:`network.Network` through pyserial, exactly as with
hardware. It lives in the faces layer: the host layer never imports the simulator.

Timeline (device clock = the track's time): the subject holds the clip's first frame from power-on until
``clip_start_s = lead_s + stance_s``, then plays the clip. The host's stance window lies inside the hold (its
calibration uses the clip's first frame as the stance pose), and ``capture_start`` is marked at ``clip_start_s``,
``capture_end`` at the clip's last frame, so baking the take at the clip's own rate gives the clip's frames one for
one (same count, same times from 0) and the stance period is left out.

Pacing: by default the emulator is not paced to the wall clock (``Basestation(net, paced=False)``): simulated
time runs as fast as the host keeps up while a capture or a request is under way (one step at a time, only once
the serial output is drained, so nothing is dropped), and stands still while nothing waits on it, so the host's
own delays cost no simulated time; ``paced=True`` serves in real time as ``orient2 basestation`` does. Host
latency figures mean nothing in the un-paced mode.

Path (:func:`path_error`): the baked root's horizontal path (root motion from foot contacts) against the source's.

Fidelity (:func:`fidelity`): per-frame angle between baked and source *world* orientations of the mapped segments
(degrees), and world joint position error over all joints (cm) with the source's root position (the system tracks
no position, the root stays at its stance position), clip units converted to metres by the same 1.70 m subject
scaling the simulator uses (``motion.SUBJECT_HEIGHT_M / skeleton.height()``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from orient2_core.body.bake import journal_heading
from orient2_core.body.mapping import Mapping, suggest_mapping
from orient2_core.body.stance import Calibration, second_stance, stance_pose
from orient2_core.body.take import TakeWriter, read_take
from orient2_core.device.firmware import Device
from orient2_core.device.motion import SUBJECT_HEIGHT_M, min_jerk
from orient2_core.errors import LinkError, MappingError
from orient2_core.formats.bvh import read_bvh
from orient2_core.host.capture import Capture, StatusLine, TakeSummary, record
from orient2_core.host.network import Frame, Network
from orient2_core.host.plugins import FramePlugin
from orient2_core.link.basestation import ForkedStation, subject_devices
from orient2_core.link.mac import TdmaNetwork
from orient2_core.link.radio import Bernoulli, NoLoss
from orient2_core.model import quat
from orient2_core.model.calibration import DeviceCalibration, RawBlock
from orient2_core.model.skeleton import Animation
from orient2_core.sim.tracker import TrackerSpec, tracker_stream

__all__ = ["Fidelity", "PathError", "SimulatedCapture", "SimulatedDevice", "fidelity", "held_clip", "path_error",
           "simulate_take", "turned"]

def held_clip(animation: Animation, hold_s: float) -> Animation:
    """``animation`` with its first frame held for ``hold_s`` (a whole number of frames) before it plays."""
    n = round(hold_s * animation.rate_hz)
    rot = np.concatenate([np.repeat(animation.rotations[:1], n, axis=0), animation.rotations])
    trans = np.concatenate([np.repeat(animation.translations[:1], n, axis=0), animation.translations])
    return Animation(animation.skeleton, rot, trans, animation.rate_hz)


def turned(anim: Animation, heading_rad: float) -> Animation:
    """``anim`` with its root turned to face compass bearing ``heading_rad`` (clockwise from above; the clip's +Z
    faces north): a rotation about +Y by ``-heading_rad`` of the root's rotation and position."""
    if heading_rad == 0.0:
        return anim
    turn = quat.from_axis_angle([0.0, 1.0, 0.0], -heading_rad)
    rot, trans = anim.rotations.copy(), anim.translations.copy()
    rot[:, 0] = quat.multiply(turn, rot[:, 0])
    trans[:, 0] = quat.rotate(turn, trans[:, 0])
    return Animation(anim.skeleton, rot, trans, anim.rate_hz)


def _with_heading_pose(anim: Animation, hold_s: float, heading_s: float,
                       move_s: float = 1.0) -> tuple[Animation, float, tuple[float, float]]:
    """``anim`` preceded by its first frame held ``hold_s``, a move to the heading pose, ``heading_s`` held, and a
    move back; the clip's start (s) and the heading pose's settled window (device clock)."""
    if not heading_s > 0.6:
        raise ValueError(f"the heading pose needs more than 0.6 s, got {heading_s}")
    rate = anim.rate_hz
    a = stance_pose(anim.skeleton, anim, 0)
    b = second_stance(anim.skeleton, a)
    n_hold, n_move, n_b = (round(x * rate) for x in (hold_s, move_s, heading_s))
    s = min_jerk(np.arange(1, n_move + 1) / n_move)[:, None]
    to_b = quat.slerp(a[0][None], b[0][None], s)
    rot = np.concatenate([np.repeat(a[0][None], n_hold, 0), to_b, np.repeat(b[0][None], n_b, 0), to_b[::-1],
                          anim.rotations])
    trans = np.concatenate([np.repeat(a[1][None], rot.shape[0] - anim.n_frames, 0), anim.translations])
    t_b = (n_hold + n_move) / rate
    return (Animation(anim.skeleton, rot, trans, rate), (n_hold + 2 * n_move + n_b) / rate,
            (t_b + 0.2, t_b + n_b / rate - 0.2))


def _device_filter(devices: Sequence[Device]) -> str | None:
    """The on-board filter preset all the simulated devices run, for the take's meta (the recorder would otherwise
    ask each device over the link, which costs the stance window simulated time), or None when they differ."""
    presets = {d.config.filter_preset for d in devices}
    return presets.pop() if len(presets) == 1 else None


def _device_clock_offset_s(frame: Frame) -> float:
    """Device clock minus capture clock, from one frame (the simulated devices' clocks start at 0 together and
    drift by at most 40 ppm; a device samples when it hears the sync, a sync airtime after the frame start)."""
    present = frame.present
    if not present.any():
        raise LinkError(f"frame {frame.number} holds no sample to align the clocks with")
    return float(np.median(frame.sample_time_s[present])) - frame.frame_time_s


@dataclass(frozen=True, eq=False)
class SimulatedDevice:
    """What a simulated device left behind (its state lives in the emulator's process): its address, the
    calibration in its EEPROM, its gyro's selected range (rad/s: where it saturates) and, when asked for (``raw``),
    every raw sensor sample it took."""

    address: int
    calibration: DeviceCalibration
    gyro_full_scale_rad_s: float
    raw: RawBlock | None


def _left_behind(net: TdmaNetwork, raw: bool) -> list[SimulatedDevice]:
    """The devices' end state, in address order (run in the emulator's process: ``ForkedStation``'s ``final``)."""
    return [SimulatedDevice(a, mac.source.calibration, mac.source.sensors.gyro.full_scale,
                            mac.source.raw_samples() if raw else None) for a, mac in sorted(net.devices.items())]


@dataclass(eq=False)
class SimulatedCapture:
    """A simulated capture: the source clip, the mapping, where the clip started on the take's clock, the
    session summary and what the devices left behind (their calibrations and raw samples)."""

    clip: Animation
    mapping: Mapping
    clip_start_s: float
    summary: TakeSummary
    devices: list[SimulatedDevice]
    #: the calibration with the estimated heading, when the subject held the heading pose (``heading_s``)
    heading: Calibration | None = None
    #: wall seconds spent making the devices (motion tracks, sensors, filters) and running the simulated link
    #: (radio, MAC, firmware: ``Basestation.stats["link_s"]``), for the simulation's speed figures
    setup_s: float = 0.0
    link_s: float = 0.0


def simulate_take(clip: str | os.PathLike[str] | Animation, out: str | os.PathLike[str], *,
                  mapping: Mapping | None = None, loss: float = 0.01, seed: int = 0, stance_s: float = 2.0,
                  lead_s: float = 0.6, rate_hz: float = 64.0, paced: bool = False, raw: bool = False,
                  overwrite: bool = False, status: StatusLine | None = None,
                  prompt: Callable[[str], None] | None = None,
                  tracker: TrackerSpec | None = None, heading_s: float | None = None,
                  subject_heading_rad: float = 0.0, plugins: Sequence[FramePlugin] = ()) -> SimulatedCapture:
    """Simulate the subject wearing the devices and record the take ``out`` through the emulator (module
    docstring). Without ``mapping``, the suggested 15-device layout (:class:`MappingError` if there is none).
    ``tracker``: also journal a simulated external position tracker's stream (:mod:`orient2_core.sim.tracker`).
    ``heading_s``: after the stance the subject holds the heading pose (:func:`stance.second_stance`) this long;
    the window is marked ``heading_start``/``heading_end`` and the take gets the calibration with the estimated
    heading (:func:`bake.heading_calibration`; :class:`MappingError` if the poses do not give one).
    ``subject_heading_rad``: the subject faces this compass bearing (the devices feel the clip turned so), while
    the stance model faces north as usual; the recorded calibration assumes north (:func:`turned`).
    ``plugins`` receive the posed frames once calibrated (e.g. VMC out)."""
    anim = read_bvh(clip) if not isinstance(clip, Animation) else clip
    if mapping is None:
        mapping = suggest_mapping(anim.skeleton)
    mapping.validate(anim.skeleton)
    if not 0.0 <= loss < 1.0:
        raise LinkError(f"loss must be in [0, 1), got {loss}")
    clip_start_s = round((lead_s + stance_s) * anim.rate_hz) / anim.rate_hz
    worn = held_clip(anim, clip_start_s)
    window_b = None
    if heading_s is not None:  # stance, then the heading pose (arms lowered), then back, then the clip
        worn, clip_start_s, window_b = _with_heading_pose(anim, lead_s + stance_s + 0.3, heading_s)
    worn = turned(worn, subject_heading_rad)
    t0 = time.perf_counter()
    devices = subject_devices(worn, mapping.joints, seed=seed, raw=raw)
    setup_s = time.perf_counter() - t0
    net = TdmaNetwork(devices, addresses=sorted(mapping.device_ids), loss=Bernoulli(loss) if loss else NoLoss(),
                      seed=seed)
    with ForkedStation(net, paced=paced, final=lambda n: _left_behind(n, raw)) as station:
        with Network.open(station.path, timeout_s=5.0) as host:
            capture = Capture(sorted(mapping.device_ids), rate_hz, skeleton=anim.skeleton, mapping=mapping,
                              stance=stance_pose(anim.skeleton, anim, 0), plugins=plugins)
            try:
                summary = record(host, capture, out, stance_s=stance_s, seconds=(anim.n_frames - 1) / anim.rate_hz,
                                 capture_start=lambda f: clip_start_s - _device_clock_offset_s(f), timeout_s=10.0,
                                 status=status, say=prompt, overwrite=overwrite,
                                 meta={"simulated_clip": str(clip) if not isinstance(clip, Animation) else None,
                                       "loss": loss, "seed": seed, "device_filter": _device_filter(devices)})
            finally:
                capture.close()
    if summary.stance_frames < 2:
        raise MappingError(f"the simulated capture started too late for a stance window before {clip_start_s} s")
    heading = None
    if window_b is not None:
        shift = clip_start_s - read_take(out).marks["capture_start"]  # device clock minus the take's clock
        heading = journal_heading(out, (window_b[0] - shift, window_b[1] - shift), skeleton=anim.skeleton,
                                  mapping=mapping, stance=stance_pose(anim.skeleton, anim, 0))
    if tracker is not None:  # the external reference point's stream, journalled beside the devices' (tracker.py)
        start = read_take(out).marks["capture_start"]
        point, arrival, ned, stamps = tracker_stream(turned(anim, subject_heading_rad), start, tracker,
                                                     hold_s=min(1.0, clip_start_s))
        with TakeWriter.reopen(out) as writer:
            writer.append_positions(point, arrival, ned, source="simulated tracker", capture_times_s=stamps)
    return SimulatedCapture(anim, mapping, clip_start_s, summary, station.final, heading, setup_s,
                            station.stats["link_s"])


@dataclass(frozen=True)
class Fidelity:
    """Errors of a baked animation against its source (module docstring)."""

    rot_mean_deg: float
    rot_p95_deg: float
    pos_mean_cm: float
    pos_p95_cm: float
    frames: int

    def as_dict(self) -> dict[str, float]:
        return {k: round(float(v), 4) for k, v in vars(self).items()}


def fidelity(source: Animation, baked: Animation, mapping: Mapping,
             keep: NDArray[np.bool_] | None = None) -> Fidelity:
    """Compare ``baked`` with ``source`` frame by frame (same skeleton, same frame count). ``keep`` (F, D) selects
    which samples count (D: the mapped segments in ``mapping.joint_indices`` order): rotations where True,
    positions on the frames where every segment is True (NaN if none); default all."""
    if baked.n_frames != source.n_frames or len(baked.skeleton) != len(source.skeleton):
        raise ValueError(f"baked animation has {baked.n_frames} frames x {len(baked.skeleton)} joints, the source "
                         f"{source.n_frames} x {len(source.skeleton)}")
    joints = mapping.joint_indices(source.skeleton)
    pos_src, rot_src = source.forward_kinematics()
    trans = baked.translations.copy()
    trans[:, 0] = source.translations[:, 0]
    pos, rot = Animation(baked.skeleton, baked.rotations, trans, baked.rate_hz).forward_kinematics()
    keep = np.ones((source.n_frames, len(joints)), bool) if keep is None else np.asarray(keep, bool)
    if keep.shape != (source.n_frames, len(joints)) or not keep.any():
        raise ValueError(f"keep must be a ({source.n_frames}, {len(joints)}) mask selecting something")
    ang = np.degrees(quat.angle_between(rot[:, joints], rot_src[:, joints]))[keep]
    whole = keep.all(axis=1)
    cm = np.linalg.norm(pos[whole] - pos_src[whole], axis=-1) * (100.0 * SUBJECT_HEIGHT_M / source.skeleton.height())
    pos_mean, pos_p95 = (float(cm.mean()), float(np.percentile(cm, 95))) if cm.size else (np.nan, np.nan)
    return Fidelity(float(ang.mean()), float(np.percentile(ang, 95)), pos_mean, pos_p95, int(whole.sum()))


@dataclass(frozen=True)
class PathError:
    """The baked root's horizontal path against the source's: the source's path length and start-to-end distance
    (m), the mean and end-point distance between the two (cm), and those as fractions of the path."""

    path_m: float
    travel_m: float
    mean_cm: float
    end_cm: float

    @property
    def mean_fraction(self) -> float:
        return self.mean_cm / (100.0 * self.path_m) if self.path_m > 0 else float("nan")

    @property
    def end_fraction(self) -> float:
        return self.end_cm / (100.0 * self.path_m) if self.path_m > 0 else float("nan")


def path_error(source: Animation, baked: Animation) -> PathError:
    """How far the baked root (root motion) strays from the source's, horizontally (Y-up clips), at the 1.70 m
    subject scaling; the source's path is measured at 10 Hz so mocap jitter does not count as distance."""
    unit = SUBJECT_HEIGHT_M / source.skeleton.height()
    src, est = source.translations[:, 0, [0, 2]], baked.translations[:, 0, [0, 2]]
    stride = max(1, round(source.rate_hz / 10))
    path = float(np.linalg.norm(np.diff(src[::stride], axis=0), axis=1).sum()) * unit
    err = np.linalg.norm(est - src, axis=1) * unit
    return PathError(path, float(np.linalg.norm(src[-1] - src[0])) * unit, float(err.mean()) * 100,
                     float(err[-1]) * 100)
