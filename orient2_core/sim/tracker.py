"""A simulated external position tracker (e.g. a camera on a hip marker): one body point's position stream with the
tracker's own rate, latency, jitter, noise and dropouts, as the paper's "single reference point" option needs.

:func:`tracker_stream` samples the clip's point (forward kinematics, Y-up clip units → NED metres at the simulator's
1.70 m subject scaling, heading 0: the clip's origin is the tracker's) every ``1 / rate_hz`` on the take's clock,
adds white position noise, drops samples at random (``dropout``) and in one occlusion of ``occlusion_s`` in the
middle of the clip, and stamps each with its arrival time: capture instant + ``latency_s`` + uniform jitter. Like
real camera trackers (which report their own pipeline latency with every frame, e.g. OptiTrack's NatNet and
Vicon's DataStream), it also stamps each sample's capture instant (``stamped``): arrival minus the latency it
knows of (``latency_s``), so the stamp misses only the transport jitter it cannot see. The stream is journalled
in the take (:meth:`orient2_core.body.take.TakeWriter.append_positions`) and fused at bake.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from orient2_core.body.mapping import suggest_layout
from orient2_core.device.motion import SUBJECT_HEIGHT_M
from orient2_core.model import frames
from orient2_core.model.skeleton import Animation

__all__ = ["TrackerSpec", "tracker_stream"]


@dataclass(frozen=True)
class TrackerSpec:
    """The simulated tracker: ``point`` (joint name; None = the layout's pelvis), its rate, latency and jitter
    (s), noise (m, per axis), random dropout probability, one occlusion (s) mid-clip, and whether it stamps its
    samples' capture instants (``stamped``; else bake estimates the latency)."""

    point: str | None = None
    rate_hz: float = 30.0
    latency_s: float = 0.05
    jitter_s: float = 0.005
    noise_m: float = 0.004
    dropout: float = 0.05
    occlusion_s: float = 0.5
    stamped: bool = True
    seed: int = 0


def tracker_stream(clip: Animation, clip_start_s: float, spec: TrackerSpec,
                   hold_s: float = 1.0) -> tuple[str, NDArray[np.float64], NDArray[np.float64],
                                                 NDArray[np.float64] | None]:
    """(point, arrival times (n,) on the take's clock, positions (n, 3) NED metres, capture stamps (n,) on the
    take's clock or None when not ``spec.stamped``) of ``clip`` played from ``clip_start_s`` (its first frame held
    for ``hold_s`` before that)."""
    point = spec.point or suggest_layout(clip.skeleton)["pelvis"]
    joint = clip.skeleton.index(point)
    pos, _ = clip.forward_kinematics()
    unit = SUBJECT_HEIGHT_M / clip.skeleton.height()
    t_clip = np.arange(-hold_s, clip.duration_s + 1e-9, 1.0 / spec.rate_hz)
    frame = np.clip(t_clip * clip.rate_hz, 0, clip.n_frames - 1)
    i = np.minimum(np.floor(frame).astype(int), clip.n_frames - 2) if clip.n_frames > 1 else np.zeros_like(frame, int)
    f = (frame - i)[:, None]
    yup = pos[i, joint] * (1 - f) + pos[np.minimum(i + 1, clip.n_frames - 1), joint] * f
    ned = frames.convert_vectors(frames.NED_FROM_YUP, yup) * unit
    rng = np.random.default_rng(spec.seed)
    ned = ned + rng.normal(0.0, spec.noise_m, ned.shape)
    keep = rng.random(t_clip.size) >= spec.dropout
    mid = clip.duration_s / 2
    keep &= ~((t_clip > mid - spec.occlusion_s / 2) & (t_clip < mid + spec.occlusion_s / 2))
    arrival = clip_start_s + t_clip + spec.latency_s + rng.uniform(0.0, spec.jitter_s, t_clip.size)
    stamps = arrival[keep] - spec.latency_s if spec.stamped else None
    return point, arrival[keep], ned[keep], stamps
