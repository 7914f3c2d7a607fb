"""Baking: a take journal → an :class:`~orient2_core.model.skeleton.Animation` → BVH or USD.

Steps: choose the calibration(s) (the take's own, applied piecewise from each one's ``valid_from_s``; or one
computed now from the take's stance window, e.g. with another mapping); choose the output times (``times_s``, or
``capture_start`` + k / ``fps`` up to ``capture_end``, the marks the recorder writes; the stance period before
``capture_start`` is left out; ``fps`` defaults to the take's rate); resample each device's valid samples at those
times by slerp on the take's clock (:meth:`Take.times_s`: the capture clock's frame start times, common to all
devices, else each device's sample timestamps); pose (:func:`orient2_core.body.stance.pose`); write through
:mod:`orient2_core.formats.exporters` (BVH: root 6 channels, ZXY by default; USD: UsdSkel, Y-up or Z-up).

Missing data: between two valid samples closer than ``max_gap_s`` (default 1.5 sample periods) the device is
interpolated; across a longer gap, before its first or after its last sample, it holds the nearest earlier
(else the first) valid sample and the joint is flagged in :attr:`Bake.held`. A device never heard from leaves its
joint following its parent like an unmapped one. Output time 0 is the capture start.

Root motion (``root_motion``, on by default): the root's translation comes from the posed frames'
foot contacts (:func:`orient2_core.body.root_motion.root_trajectory`, recomputed at every bake, so re-baking with
other thresholds changes them; the contacts are kept in :attr:`Bake.contacts`), starting at the stance root
position; off (or a skeleton without two legs to find feet on), the root stays at its stance position. A take
holding an external position stream for a body point (a ``position`` record, e.g. a camera tracker) anchors the
root's horizontal path to it (``reference``, on by default; :func:`orient2_core.body.root_motion.fuse_reference`:
the stream's latency estimated, its noise averaged, dropouts bridged), the fit in :attr:`Bake.reference`.

Acceleration tilt (``tilt``, with root motion): the lean a change of the body's velocity leaves in every device's
estimate (its filter low-passes the accelerometer) is predicted from the root's path and taken off the body
(:mod:`orient2_core.body.tilt`), and root motion runs again. By default only for takes whose ``meta`` says the devices
ran the default on-board filter (``"device_filter": "ours"``, which ``host.capture.record`` journals from the
devices' configuration): on other orientations it would add the lean it removes. The filters start settled at rest
when the take's stance or heading-pose window ends just before its capture (:data:`STILL_BEFORE_S`), else on the
motion the take starts in.

Stay aligned (``align``, off by default): the body-model heading correction of
:class:`orient2_core.body.align.StayAligned` (the knees' hinge constraint) is run over the resampled device
orientations before posing, causally in output-time order, one filter per calibration; the corrections applied are
kept in :attr:`Bake.heading_corrections`. Off by default: on the drift bench it splits a disturbed segment's error
with its sound neighbour rather than removing it (``bench/drift.py``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.body.align import AlignParams, StayAligned
from orient2_core.body.mapping import Mapping, suggest_mapping
from orient2_core.body.root_motion import (
    ReferenceFit,
    RootMotionParams,
    fuse_reference,
    point_positions,
    root_trajectory,
    sole_points,
)
from orient2_core.body.stance import Calibration, calibrate, estimate_heading, pose, second_stance, stance_pose
from orient2_core.body.take import Take, TakeWriter, read_take
from orient2_core.body.tilt import TILT_FILTER, remove_acceleration_tilt
from orient2_core.errors import MappingError, TakeError
from orient2_core.formats.exporters import check_suffix, write_animation
from orient2_core.model import frames, quat
from orient2_core.model.skeleton import Animation, Skeleton

__all__ = ["MAX_HEADING_RESIDUAL_DEG", "Bake", "bake", "bake_file", "heading_calibration", "journal_heading",
           "output_times", "stance_calibration", "with_heading"]

#: Output frames posed at a time: bounds the working arrays (≈ 40 MB for 21 joints) whatever the take's length.
_CHUNK_FRAMES = 1 << 15
#: a take whose stance (or heading pose) window ends at most this long before its first output frame starts at rest
#: for the acceleration-tilt model (the subject then stood still); otherwise it starts in steady motion
STILL_BEFORE_S = 1.0


@dataclass(eq=False)
class Bake:
    """A baked take: the animation, its absolute output times on the take's sample clock (F,), and (F, J) flags
    where a joint's device data was held rather than measured."""

    animation: Animation
    times_s: NDArray[np.float64]
    held: NDArray[np.bool_]
    calibrations: list[Calibration]
    #: (F, feet) foot contacts found by root motion (None when it was off or the skeleton has no feet to find)
    contacts: NDArray[np.bool_] | None = None
    #: the external reference point's fit when the take holds a position stream and it was fused
    reference: ReferenceFit | None = None
    #: (F, D) heading corrections (rad) stay-aligned applied per frame and device of the first calibration's
    #: mapping (None when it was off)
    heading_corrections: NDArray[np.float64] | None = None

    @property
    def held_fraction(self) -> float:
        mapped = np.zeros(len(self.animation.skeleton), bool)
        for c in self.calibrations:
            mapped[c.mapping.joint_indices(self.animation.skeleton)] = True
        return float(self.held[:, mapped].mean()) if self.held.size and mapped.any() else 0.0


def output_times(take: Take, fps: float | None = None) -> NDArray[np.float64]:
    """``capture_start + k / fps`` for every k up to ``capture_end`` (marks; else the first/last sample time)."""
    rate = take.rate_hz if fps is None else float(fps)
    if not (np.isfinite(rate) and rate > 0):
        raise TakeError(f"output rate must be positive, got {rate}", path=take.path)
    valid = np.where(take.missing, np.nan, take.times_s())
    if take.n_frames == 0 or np.all(np.isnan(valid)):
        raise TakeError("the take holds no valid samples", path=take.path)
    start = take.marks.get("capture_start", float(np.nanmin(valid)))
    end = take.marks.get("capture_end", float(np.nanmax(valid)))
    if end < start:
        raise TakeError(f"capture ends ({end:.3f} s) before it starts ({start:.3f} s)", path=take.path)
    n = int(np.floor((end - start) * rate + 1e-6)) + 1
    return start + np.arange(n) / rate


def _device_series(times_s: NDArray[np.float64], quats: NDArray[np.float64],
                   missing: NDArray[np.bool_]) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Each device's valid samples (strictly increasing times, sign-continuous quaternions)."""
    series = []
    for k in range(quats.shape[1]):
        ok = ~missing[:, k] & np.isfinite(times_s[:, k])
        ts, qs = times_s[ok, k], quats[ok, k]
        if ts.size and np.any(np.diff(ts) <= 0):  # repeated or reordered timestamps: keep one sample per instant
            ts, first = np.unique(ts, return_index=True)
            qs = qs[first]
        series.append((ts, quat.make_continuous(qs) if ts.size else qs))
    return series


def _evaluate(series: list[tuple[NDArray[np.float64], NDArray[np.float64]]], t_out: NDArray[np.float64],
              max_gap_s: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    out = np.empty((t_out.shape[0], len(series), 4))
    held = np.zeros((t_out.shape[0], len(series)), bool)
    for k, (ts, qs) in enumerate(series):
        if ts.size == 0:
            out[:, k] = quat.identity()
            held[:, k] = True
            continue
        i = np.clip(np.searchsorted(ts, t_out, side="right") - 1, 0, ts.size - 1)
        j = np.minimum(i + 1, ts.size - 1)
        gap = ts[j] - ts[i]
        inside = (t_out >= ts[i]) & (j > i) & (gap <= max_gap_s)
        frac = np.where(inside, (t_out - ts[i]) / np.where(gap > 0, gap, 1.0), 0.0)
        out[:, k] = quat.slerp(qs[i], qs[j], np.clip(frac, 0.0, 1.0))
        held[:, k] = ~inside & ~np.isclose(t_out, ts[i], rtol=0.0, atol=1e-9)
    return out, held


def _columns(take: Take, device_ids: tuple[int, ...]) -> list[int]:
    absent = [d for d in device_ids if d not in take.device_ids]
    if absent:
        raise MappingError(f"{take.path}: no data for mapped device(s) {absent}; the take has devices "
                           f"{list(take.device_ids)}")
    return [take.device_ids.index(d) for d in device_ids]


def _window(take: Take, mapping: Mapping, t0: float, t1: float, what: str) -> tuple[NDArray[np.float64],
                                                                                      NDArray[np.bool_]]:
    """The mapped devices' samples (N, D, 4) and missing flags (N, D) of the frames between ``t0`` and ``t1``."""
    idx = _columns(take, mapping.device_ids)
    q, miss, st = take.quats()[:, idx], take.missing[:, idx], take.times_s()[:, idx]
    outside = ~((st >= t0) & (st <= t1))
    rows = np.flatnonzero(~(miss | outside).all(axis=1))
    if rows.size == 0:
        raise MappingError(f"{take.path}: no samples in the {what} window {t0:.3f}..{t1:.3f} s")
    return q[rows], (miss | outside)[rows]


def stance_calibration(take: Take, skeleton: Skeleton, mapping: Mapping, *, stance: tuple | None = None,
                       heading_rad: float = 0.0) -> Calibration:
    """Calibrate from the take's stance window (marks ``stance_start`` .. ``stance_end``)."""
    if "stance_start" not in take.marks or "stance_end" not in take.marks:
        raise MappingError(f"{take.path}: the take marks no stance window (stance_start/stance_end), so it cannot "
                           "be calibrated; give a calibration")
    q, miss = _window(take, mapping, take.marks["stance_start"], take.marks["stance_end"], "stance")
    return calibrate(skeleton, mapping, q, stance=stance, heading_rad=heading_rad, missing=miss, valid_from_s=None)


#: a heading fit worse than this (RMS, degrees) means the subject did not hold the two poses as modelled
MAX_HEADING_RESIDUAL_DEG = 5.0


def heading_calibration(take: Take, skeleton: Skeleton, mapping: Mapping, stance: tuple, second: tuple, *,
                        max_residual_deg: float = MAX_HEADING_RESIDUAL_DEG) -> Calibration:
    """Calibrate from the stance window with the subject's heading estimated from it and a second pose held in
    the window marked ``heading_start`` .. ``heading_end`` (:func:`orient2_core.body.stance.second_stance`, e.g.
    arms lowered from a T-pose): :func:`orient2_core.body.stance.estimate_heading` — the mounting offsets cancel in
    each device's rotation between the poses, so every strap's yaw follows. ``extra`` keeps ``heading_rad``,
    ``heading_residual_deg`` and ``second_spread_deg`` (per device). A bad pair of poses (no rotation about a
    horizontal axis, or a residual above ``max_residual_deg``: the subject moved more than the arms) is a
    :class:`MappingError` saying so."""
    for mark in ("stance_start", "stance_end", "heading_start", "heading_end"):
        if mark not in take.marks:
            raise MappingError(f"{take.path}: the take marks no {mark}, so the heading cannot be estimated")
    qa, ma = _window(take, mapping, take.marks["stance_start"], take.marks["stance_end"], "stance")
    qb, mb = _window(take, mapping, take.marks["heading_start"], take.marks["heading_end"], "heading pose")
    # valid from the stance window's end, as the capture engine's own stance calibration is, which it supersedes
    cal = calibrate(skeleton, mapping, qa, stance=stance, missing=ma, valid_from_s=take.marks["stance_end"])
    try:
        return with_heading(skeleton, cal, qb, mb, second=second, max_residual_deg=max_residual_deg)
    except MappingError as exc:
        raise MappingError(f"{take.path}: {exc}") from None


def with_heading(skeleton: Skeleton, calibration: Calibration, second_quats: ArrayLike,
                 missing: ArrayLike | None = None, *, second: tuple | None = None,
                 max_residual_deg: float = MAX_HEADING_RESIDUAL_DEG) -> Calibration:
    """``calibration`` (a stance calibration, any heading assumed) with the subject's heading estimated from the
    device samples (N, D, 4) of a second pose held after it (``second``, default :func:`stance.second_stance` of
    its stance: the arms lowered 60°), for a live session that kept no stance window: the stance's mean device
    orientations come back from the calibration itself (``Q = H M W_stance O``), so every strap's yaw follows as in
    :func:`heading_calibration` (same ``extra`` figures, same :class:`MappingError` for a bad pair of poses)."""
    calibration.check(skeleton)
    stance = (calibration.stance_rotations, calibration.stance_translations)
    second = second_stance(skeleton, stance) if second is None else second
    q = quat.normalize(np.asarray(second_quats, np.float64))
    miss = np.zeros(q.shape[:2], bool) if missing is None else np.asarray(missing, bool)
    if q.ndim != 3 or q.shape[1:] != (len(calibration.device_ids), 4) or not (~miss).any(axis=0).all():
        raise MappingError(f"the heading pose needs samples of every mapped device, shape (samples, "
                           f"{len(calibration.device_ids)}, 4), got {q.shape}")
    joints = calibration.mapping.joint_indices(skeleton)
    _, world = Animation(skeleton, np.asarray(stance[0])[None], np.asarray(stance[1])[None], 1.0).forward_kinematics()

    def segment_ned(psi: float) -> NDArray[np.float64]:
        return quat.multiply(quat.multiply(quat.from_axis_angle([0.0, 0.0, 1.0], psi), frames.NED_FROM_YUP),
                             world[0, joints])

    mean_a = quat.multiply(segment_ned(calibration.heading_rad), calibration.sensor_to_segment)
    mean_b = quat.mean(np.where(miss[..., None], 0.0, q))
    psi, residual = estimate_heading(skeleton, calibration.mapping, mean_a, mean_b, stance, second)
    if not residual <= max_residual_deg:
        raise MappingError(f"the stance and heading poses do not fit one heading (residual {residual:.1f} deg > "
                           f"{max_residual_deg:g}); hold both still and change only the arms")
    spread = np.degrees(quat.angle_between(np.where(miss[..., None], mean_b, q), mean_b[None])).max(axis=0)
    extra = {**calibration.extra, "heading_rad": psi, "heading_residual_deg": residual,
             "second_spread_deg": [float(x) for x in spread]}
    return replace(calibration, sensor_to_segment=quat.multiply(quat.conjugate(segment_ned(psi)), mean_a),
                   heading_rad=psi, extra=extra)


def journal_heading(path: str | os.PathLike[str], window_s: tuple[float, float], *, skeleton: Skeleton | None = None,
                    mapping: Mapping | None = None, stance: tuple | None = None) -> Calibration:
    """Mark the heading pose's window (``heading_start``, ``heading_end``: the take's clock) in the take journal at
    ``path`` and journal the calibration :func:`heading_calibration` estimates from it and the stance window (it
    supersedes the stance's own, so a bake uses it). ``skeleton``/``mapping`` default to the take's, ``stance`` to
    its first calibration's stance (else the rest pose); the heading pose is :func:`stance.second_stance` of it.
    The marks are journalled whatever the fit says (a re-bake can try again); a bad pair of poses is the
    :class:`MappingError` of :func:`heading_calibration`, with no calibration written."""
    take = read_take(path)
    skeleton = skeleton or take.skeleton
    mapping = mapping or take.mapping
    if skeleton is None or mapping is None:
        raise TakeError("the take holds no skeleton and mapping to estimate a heading with", path=take.path)
    if stance is None:
        first = take.calibrations[0] if take.calibrations else None
        stance = stance_pose(skeleton) if first is None else (first.stance_rotations, first.stance_translations)
    take.marks["heading_start"], take.marks["heading_end"] = (float(t) for t in window_s)
    with TakeWriter.reopen(path) as writer:
        writer.mark("heading_start", take.marks["heading_start"])
        writer.mark("heading_end", take.marks["heading_end"])
        cal = heading_calibration(take, skeleton, mapping, stance, second_stance(skeleton, stance))
        writer.add_calibration(cal)  # same validity as the stance's own, later in the journal: it supersedes it
    return cal


def bake(take: Take, *, fps: float | None = None, times_s: ArrayLike | None = None, skeleton: Skeleton | None = None,
         mapping: Mapping | None = None, calibration: Calibration | None = None, recalibrate: bool = False,
         stance: tuple | None = None, heading_rad: float | None = None, max_gap_s: float | None = None,
         root_motion: bool | RootMotionParams = True, reference: bool = True,
         align: bool | AlignParams = False, tilt: bool | None = None) -> Bake:
    """Bake ``take`` into an animation (see the module docstring). ``mapping`` or ``recalibrate`` re-calibrate from
    the take's stance window (with the take's mapping, else the suggested 15-device layout, when no mapping),
    against ``stance`` (:func:`orient2_core.body.stance.stance_pose`) and ``heading_rad``; both default to those of the
    take's first calibration (the same subject in the same stance), else the rest pose and 0 (facing north).
    ``root_motion``: True (default thresholds), :class:`RootMotionParams`, or False (the root stays put).
    ``reference``: fuse the take's external position stream (a tracked body point), if it holds one.
    ``align``: True (default constants) or :class:`AlignParams` runs the stay-aligned heading correction.
    ``tilt``: with root motion, take the devices' filters' acceleration lean off the body (:mod:`.tilt`); None
    (default): when the take says its devices ran the default on-board filter (``meta["device_filter"]``)."""
    skeleton = skeleton or take.skeleton
    if skeleton is None:
        raise TakeError("the take holds no skeleton; give one", path=take.path)
    if calibration is not None:
        calibrations = [calibration]
    elif mapping is not None or recalibrate or not take.calibrations:
        use = mapping or take.mapping or suggest_mapping(skeleton)
        first = take.calibrations[0] if take.calibrations else None
        if stance is None and first is not None:
            stance = (first.stance_rotations, first.stance_translations)
        if heading_rad is None:
            heading_rad = first.heading_rad if first is not None else 0.0
        calibrations = [stance_calibration(take, skeleton, use, stance=stance, heading_rad=heading_rad)]
    else:
        calibrations = sorted(take.calibrations, key=lambda c: -np.inf if c.valid_from_s is None else c.valid_from_s)
    t_out = output_times(take, fps) if times_s is None else np.asarray(times_s, np.float64)
    if t_out.ndim != 1 or t_out.size == 0 or np.any(np.diff(t_out) <= 0):
        raise TakeError("output times must be a non-empty increasing 1-D array", path=take.path)
    rate = float(fps) if fps is not None else (take.rate_hz if times_s is None or t_out.size < 2
                                               else 1.0 / float(np.median(np.diff(t_out))))
    gap = 1.5 / take.rate_hz if max_gap_s is None else float(max_gap_s)
    n_j = len(skeleton)
    rotations = np.empty((t_out.size, n_j, 4))
    translations = np.empty((t_out.size, n_j, 3))
    held = np.zeros((t_out.size, n_j), bool)
    quats, times = take.quats(), take.times_s()
    corrections = None
    starts = [-np.inf if c.valid_from_s is None else c.valid_from_s for c in calibrations]
    bounds = np.searchsorted(t_out, [*starts[1:], np.inf], side="left")
    lo = 0
    for c, hi in zip(calibrations, bounds, strict=True):
        idx = _columns(take, c.device_ids)
        series = _device_series(times[:, idx], quats[:, idx], take.missing[:, idx])
        heard = np.array([ts.size > 0 for ts, _ in series])
        joints = c.mapping.joint_indices(skeleton)
        aligner = None if align is False else StayAligned(skeleton, c, align if isinstance(align, AlignParams)
                                                          else None)
        if aligner is not None and corrections is None:
            corrections = np.zeros((t_out.size, len(c.device_ids)))
        for a in range(lo, hi, _CHUNK_FRAMES):  # bounded working memory for long takes
            b = min(a + _CHUNK_FRAMES, hi)
            q, h = _evaluate(series, t_out[a:b], gap)
            if aligner is not None:
                q, x = aligner.correct(q, rate)
                if x.shape[1] == corrections.shape[1]:
                    corrections[a:b] = x
            rotations[a:b], _ = pose(skeleton, c, q, np.broadcast_to(~heard, h.shape))
            translations[a:b] = c.stance_translations
            held[a:b, joints] = h
            if a > 0:  # each chunk is sign-continuous; flip it whole where it starts against the previous frame
                flip = np.sum(rotations[a] * rotations[a - 1], axis=-1) < 0
                rotations[a:b, flip] *= -1.0
        lo = hi
    contacts = _root_motion(skeleton, calibrations[0], rotations, translations, rate, root_motion)
    if tilt is None:
        tilt = take.meta.get("device_filter") == TILT_FILTER
    if tilt and contacts is not None:  # the path's accelerations lean every estimate: take that off, pin again
        params = root_motion if isinstance(root_motion, RootMotionParams) else RootMotionParams()
        still = [take.marks[m] for m in ("stance_end", "heading_end") if m in take.marks]
        at_rest = bool(still) and t_out[0] - max(still) <= STILL_BEFORE_S  # else Record was pressed mid-motion
        remove_acceleration_tilt(rotations, translations, rate, params.unit_m(skeleton),
                                 gravity_m_s2=params.gravity_m_s2, at_rest=at_rest)
        contacts = _root_motion(skeleton, calibrations[0], rotations, translations, rate, root_motion)
    fit = None
    if reference and take.positions and contacts is not None:
        fit = _fuse_reference(take, skeleton, calibrations[0], rotations, translations, t_out, root_motion,
                              contacts.any(axis=1))
    return Bake(Animation(skeleton, rotations, translations, rate), t_out, held, calibrations, contacts, fit,
                corrections)


def _fuse_reference(take: Take, skeleton: Skeleton, calibration: Calibration, rotations: NDArray[np.float64],
                    translations: NDArray[np.float64], t_out: NDArray[np.float64],
                    option: bool | RootMotionParams, grounded: NDArray[np.bool_]) -> ReferenceFit | None:
    """Anchor the root's horizontal path to the take's external position stream (the first point the skeleton
    has); its height stays the floor's (the feet define it, and a foot must not go below the floor)."""
    point = next((p for p in sorted(take.positions) if p in skeleton.names), None)
    if point is None:
        return None
    times, ned = take.positions[point]
    stamps = take.position_capture_s.get(point)
    params = option if isinstance(option, RootMotionParams) else RootMotionParams()
    to_model = quat.conjugate(quat.multiply(quat.from_axis_angle([0.0, 0.0, 1.0], calibration.heading_rad),
                                            frames.NED_FROM_YUP))
    ref = quat.rotate(to_model, ned) / params.unit_m(skeleton)
    offset = point_positions(skeleton, skeleton.index(point), rotations, translations)
    fused, fit = fuse_reference(translations[:, 0], t_out, offset, times, ref, capture_times_s=stamps,
                                trusted=grounded)
    translations[:, 0, [0, 2]] = fused[:, [0, 2]]  # horizontally: the floor keeps the height (no foot below it)
    return fit


def _root_motion(skeleton: Skeleton, calibration: Calibration, rotations: NDArray[np.float64],
                 translations: NDArray[np.float64], rate_hz: float,
                 option: bool | RootMotionParams) -> NDArray[np.bool_] | None:
    """Write the root's path from foot contacts into ``translations[:, 0]``; the contacts, or None when off or
    the skeleton has no feet to find (the root then keeps its stance position)."""
    if option is False or rotations.shape[0] == 0:
        return None
    try:
        soles = sole_points(skeleton)
    except MappingError:
        return None
    params = option if isinstance(option, RootMotionParams) else None
    track = root_trajectory(skeleton, rotations, rate_hz, calibration.stance_rotations,
                            calibration.stance_translations, soles=soles, params=params)
    translations[:, 0] = track.positions
    return track.contacts


def bake_file(take_path: str | os.PathLike[str], out_path: str | os.PathLike[str], *, fps: float | None = None,
              order: str = "ZXY", mapping: Mapping | None = None, recalibrate: bool = False,
              meters_per_unit: float | None = None,
              progress: Callable[[str], None] | None = None,
              root_motion: bool | RootMotionParams = True,
              align: bool | AlignParams = False, tilt: bool | None = None) -> tuple[Bake, str]:
    """Read a take, bake it, write BVH/USD by the extension of ``out_path``; returns the bake and a summary line.
    ``meters_per_unit`` for USD (None: chosen from the skeleton, ``skeleton.guess_meters_per_unit``). ``progress``
    receives a line after each stage (read, bake, write)."""
    check_suffix(out_path, "output")  # fail before the long part, not after it
    say = progress or (lambda _line: None)
    t0 = time.perf_counter()
    take = read_take(take_path)
    say(f"read {take.n_frames} frames of {len(take.device_ids)} devices ({time.perf_counter() - t0:.1f} s)")
    result = bake(take, fps=fps, mapping=mapping, recalibrate=recalibrate, root_motion=root_motion, align=align,
                  tilt=tilt)
    anim = result.animation
    say(f"posed {anim.n_frames} frames of {len(anim.skeleton)} joints ({time.perf_counter() - t0:.1f} s)")
    write_animation(anim, out_path, order=order, meters_per_unit=meters_per_unit)
    summary = (f"baked {anim.n_frames} frames ({anim.duration_s:.2f} s at {anim.rate_hz:g} fps, "
               f"{len(anim.skeleton)} joints, {len(result.calibrations[0].device_ids)} devices, "
               f"{100 * result.held_fraction:.1f} % held) from {take_path} to {out_path} "
               f"in {time.perf_counter() - t0:.1f} s")
    return result, summary
