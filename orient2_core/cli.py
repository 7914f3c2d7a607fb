"""The ``orient2`` command line: one sub-command per job, errors as one clear line and a non-zero exit.

Each sub-command is a ``_cmd_<name>(args) -> int`` function registered in ``_build_parser``. An
:class:`~orient2_core.errors.Orient2Error` is the user's problem: one line, exit status 1. Anything else escaping
is a bug: its traceback, a line saying so, exit status ``INTERNAL_ERROR`` (70, sysexits' EX_SOFTWARE).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from orient2_core import __version__
from orient2_core.errors import Orient2Error, OutputError, one_line
from orient2_core.model import EULER_ORDERS

if TYPE_CHECKING:
    from orient2_core.body.mapping import Mapping
    from orient2_core.model.skeleton import Skeleton

#: Frame rates the commands take (capture, resampling, baking), Hz.
RATE_RANGE_HZ = (1.0, 1000.0)
#: The largest output file a command writes without being asked twice (an estimate, before any work is done).
MAX_OUTPUT_BYTES = 2 * 1024**3

# ------------------------------------------------------------------------------ argument types: refuse, never guess


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _rate_hz(text: str) -> float:
    value = _number(text)
    lo, hi = RATE_RANGE_HZ
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"{text} Hz is outside {lo:g}-{hi:g} Hz")
    return value


def _positive(text: str) -> float:
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text} must be greater than 0")
    return value


def _probability(text: str) -> float:
    value = _number(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not a probability in [0, 1)")
    return value


def _at_least_one(text: str) -> float:
    value = _number(text)
    if not value >= 1.0:
        raise argparse.ArgumentTypeError(f"{text} must be at least 1")
    return value


def _integer(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An integer type within ``lo``..``hi`` (inclusive; no upper bound for None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{text} is outside {lo}-{hi}" if hi is not None else
                                             f"{text} must be at least {lo}")
        return value

    parse.__name__ = "integer"
    return parse


_device_id = _integer(1, 254)  # radio addresses: 0 is the basestation, 255 broadcast


class _OneLineParser(argparse.ArgumentParser):
    """An argument error is one line on stderr (``orient2 convert: error: argument --fps: ...``), exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _check_output_size(n_frames: int, n_values: int, bytes_per_value: float, target: str) -> None:
    """Refuse an output whose estimated size exceeds :data:`MAX_OUTPUT_BYTES`, before any of it is computed."""
    estimate = n_frames * n_values * bytes_per_value
    if estimate > MAX_OUTPUT_BYTES:
        raise OutputError(f"{target} would be about {estimate / 1e9:.3g} GB ({n_frames} frames x {n_values} values); "
                          f"the limit is {MAX_OUTPUT_BYTES / 1e9:.3g} GB: lower --fps or shorten the input")


def _cmd_info(args: argparse.Namespace) -> int:
    from orient2_core.formats.exporters import read_animation

    anim = read_animation(args.file)
    skel = anim.skeleton
    print(f"{args.file}")
    print(f"  joints    {len(skel)} ({sum(1 for p in skel.parents if p < 0)} root), "
          f"{len(skel.end_sites)} end sites, height {skel.height():.4g} units")
    print(f"  frames    {anim.n_frames}")
    print(f"  rate      {anim.rate_hz:.6g} Hz (frame time {anim.frame_time_s:.6g} s)")
    print(f"  duration  {anim.duration_s:.3f} s")
    names = ", ".join(skel.names)
    print(f"  joint names: {names}")
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    from orient2_core.formats.exporters import read_animation, write_animation

    anim = read_animation(args.input)
    n_out = anim.n_frames if args.fps is None else math.floor(anim.duration_s * args.fps + 1e-9) + 1
    per_joint = 3 + (3 if str(args.output).lower().endswith(".bvh") else 7)  # BVH rotation (+pos); USD r, t, s
    bytes_per_value = args.precision + 6 if str(args.output).lower().endswith(".bvh") else 12
    _check_output_size(n_out, len(anim.skeleton) * per_joint, bytes_per_value, args.output)
    if args.scale != 1.0:
        anim = anim.scaled(args.scale)
    if args.fps is not None:
        anim = anim.resampled(args.fps)
    write_animation(anim, args.output, order=args.order, precision=args.precision,
                    meters_per_unit=args.meters_per_unit)
    print(f"wrote {args.output}: {len(anim.skeleton)} joints, {anim.n_frames} frames at {anim.rate_hz:.6g} Hz"
          f"{_units_note(anim.skeleton, args.output, args.meters_per_unit)}")
    return 0


def _units_note(skeleton: Skeleton, output: str, meters_per_unit: float | None) -> str:
    """For a USD output, which metersPerUnit was written and why (given, or chosen from the skeleton's height)."""
    if str(output).lower().endswith(".bvh"):
        return ""
    if meters_per_unit is not None:
        return f", metersPerUnit {meters_per_unit:g} (--meters-per-unit)"
    from orient2_core.model.skeleton import guess_meters_per_unit

    mpu, unit = guess_meters_per_unit(skeleton)
    return (f", metersPerUnit {mpu:.6g} ({unit}: the skeleton is {skeleton.height():.4g} units tall; "
            "--meters-per-unit to say otherwise)")


def _cmd_bake(args: argparse.Namespace) -> int:
    from orient2_core.body.bake import bake_file
    from orient2_core.body.mapping import load_mapping
    from orient2_core.errors import MappingError

    mapping = load_mapping(args.map) if args.map else None
    if args.rig:
        return _bake_onto_character(args, mapping)
    if args.bone_map:
        raise MappingError("--bone-map needs --rig (the character it maps onto)")
    result, summary = bake_file(args.take, args.to, fps=args.fps, order=args.order, mapping=mapping,
                                recalibrate=args.recalibrate, meters_per_unit=args.meters_per_unit,
                                progress=lambda line: print(line, file=sys.stderr),
                                root_motion=not args.no_root_motion, align=args.align,
                                tilt=False if args.no_tilt else None)
    print(summary + _units_note(result.animation.skeleton, args.to, args.meters_per_unit))
    return 0


def _bake_onto_character(args: argparse.Namespace, mapping: Mapping | None) -> int:
    """``bake --rig CHARACTER``: the take baked on its actor skeleton, retargeted onto the character's skeleton."""
    from orient2_core.body.bake import bake
    from orient2_core.body.retarget import BoneMap, Retarget, read_character
    from orient2_core.body.take import read_take
    from orient2_core.formats.exporters import check_suffix, write_animation

    check_suffix(args.to, "output")
    character, meters_per_unit = read_character(args.rig)
    bone_map = BoneMap.parse(args.bone_map) if args.bone_map else None
    result = bake(read_take(args.take), fps=args.fps, mapping=mapping, recalibrate=args.recalibrate,
                  root_motion=not args.no_root_motion, align=args.align, tilt=False if args.no_tilt else None)
    actor = result.animation
    # the actor's reference is the stance it was calibrated in (its unmapped joints keep that pose)
    rt = Retarget(actor.skeleton, character, bone_map, source_stance=result.calibrations[0].stance_rotations,
                  allow_partial=args.allow_partial)
    for warning in rt.warnings:
        print(f"orient2: warning: {warning}", file=sys.stderr)
    anim = rt.animation(actor)
    write_animation(anim, args.to, order=args.order, meters_per_unit=meters_per_unit)
    print(f"baked {anim.n_frames} frames ({anim.duration_s:.2f} s at {anim.rate_hz:g} fps) from {args.take} onto "
          f"{args.rig} ({rt.describe()}) to {args.to}")
    return 0


#: Exit status of a bug (an exception that is not an Orient2Error).
INTERNAL_ERROR = 70

DEMO_CLIP = Path(__file__).resolve().parents[1] / "examples" / "data" / "cmu_02_01.bvh"


def _cmd_demo(args: argparse.Namespace) -> int:
    import time

    from orient2_core.body.bake import bake_file
    from orient2_core.host.capture import StatusLine
    from orient2_core.sim.simulation import fidelity, path_error, simulate_take

    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    take = out / "demo.o2take"
    print(f"demo: 15 simulated devices wear {args.clip}; devices -> radio ({args.loss:.0%} loss) -> emulated "
          "basestation on a pty -> pyserial -> take journal -> BVH/USD", flush=True)
    cap = simulate_take(args.clip, take, loss=args.loss, seed=args.seed, overwrite=True, status=StatusLine(),
                        prompt=lambda line: print(f"subject: {line}", flush=True))
    print(f"recorded {cap.summary.describe()}", flush=True)
    result = None
    for name in ("demo.bvh", "demo.usda"):
        result, summary = bake_file(take, out / name, fps=cap.clip.rate_hz)
        print(summary, flush=True)
    fid = fidelity(cap.clip, result.animation, cap.mapping)
    print(f"fidelity against {args.clip} ({fid.frames} frames one for one): rotation of the 15 tracked segments "
          f"mean {fid.rot_mean_deg:.2f} deg, p95 {fid.rot_p95_deg:.2f} deg; joint positions (root from the source, "
          f"1.70 m subject) mean {fid.pos_mean_cm:.2f} cm, p95 {fid.pos_p95_cm:.2f} cm")
    path = path_error(cap.clip, result.animation)
    print(f"root motion (from the foot contacts alone): the hips walk {path.path_m:.2f} m; path error mean "
          f"{path.mean_cm:.1f} cm ({path.mean_fraction:.1%} of the path), end point {path.end_cm:.1f} cm "
          f"({path.end_fraction:.1%})")
    print(f"demo done in {time.perf_counter() - t0:.0f} s; outputs in {out}/")
    return 0


def _mapping_for(skeleton_path: str, map_path: str | None, skeleton: Skeleton,
                 device_ids: Sequence[int] | None = None, *, vmc: bool = False) -> Mapping:
    """The mapping a capture uses: ``--map``, else (a VMC source) each bone on its joint, else the one saved beside
    the skeleton, else the suggested layout."""
    from orient2_core.body.mapping import default_mapping_path, load_mapping, suggest_mapping

    if map_path:
        return load_mapping(map_path, skeleton)
    if vmc:
        from orient2_core.host.vmc import vmc_mapping

        mapping = vmc_mapping(skeleton, device_ids)
        print(f"VMC bones on the skeleton's joints: {mapping.summary()}", file=sys.stderr)
        return mapping
    saved = default_mapping_path(skeleton_path)
    if saved.exists():
        print(f"using the mapping saved beside the skeleton, {saved}", file=sys.stderr)
        return load_mapping(saved, skeleton)
    mapping = suggest_mapping(skeleton, device_ids)
    print(f"suggested layout: {mapping.summary(device_ids or ())}", file=sys.stderr)
    return mapping


def _is_vmc(port: str) -> bool:
    from orient2_core.host.source import VMC_SCHEME

    return port.lower().startswith(VMC_SCHEME)


def vmc_plugins(args: argparse.Namespace) -> list:
    """The frame plugins the command line asks for: one VMC sender per ``--vmc HOST:PORT``, the ``--log`` line
    log."""
    plugins: list = []
    if getattr(args, "vmc", None):
        from orient2_core.host.vmc import vmc_plugins as senders

        plugins = senders(args.vmc)
    if getattr(args, "log", None):
        from orient2_core.host.plugins import LineLog

        plugins.append(LineLog(args.log, overwrite=getattr(args, "overwrite", False)))
    return plugins


def _meters_per_unit(args: argparse.Namespace, skeleton: Skeleton) -> float:
    """``--meters-per-unit``, else the skeleton scaled to a 1.70 m subject."""
    from orient2_core.host.vmc import meters_per_unit

    return meters_per_unit(skeleton, getattr(args, "meters_per_unit", None))


def _report_plugins(report: dict) -> None:
    for name, r in report.items():
        print(f"{name}: {r['handled']} frames sent, {r['dropped']} dropped"
              + (f"; switched off: {r['error']}" if "error" in r else ""), file=sys.stderr)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from orient2_core.formats.bvh import read_bvh
    from orient2_core.host.capture import StatusLine
    from orient2_core.sim.simulation import simulate_take

    if not args.stance > 0:
        raise Orient2Error(f"--stance must be positive, got {args.stance}")
    clip = read_bvh(args.bvh)
    mapping = _mapping_for(args.bvh, args.map, clip.skeleton)
    plugins = vmc_plugins(args)
    cap = simulate_take(clip, args.out, mapping=mapping, loss=args.loss, seed=args.seed, stance_s=args.stance,
                        paced=args.paced, overwrite=args.overwrite, status=None if args.quiet else StatusLine(),
                        prompt=None if args.quiet else (lambda line: print(line, file=sys.stderr)),
                        heading_s=args.heading_pose, subject_heading_rad=math.radians(args.facing),
                        plugins=plugins)
    print(cap.summary.describe())
    _report_plugins(cap.summary.plugins)
    if cap.heading is not None:
        _say_heading(cap.heading)
    print(f"bake it frame for frame with the clip: orient2 bake {args.out} --to OUT.bvh --fps {clip.rate_hz:g}")
    return 0


def _say_heading(calibration: Any) -> None:
    extra = calibration.extra
    print(f"heading from the second pose: {math.degrees(extra['heading_rad']):.1f} deg (fit residual "
          f"{extra['heading_residual_deg']:.2f} deg, stillness worst {max(extra['second_spread_deg']):.2f} deg); "
          "the take's calibration uses it")


#: ``record --heading-pose``: after the stance window the operator has this long to read the prompt and lower the
#: arms (a reaction of ~0.5 s and an unhurried ~1 s move, with margin), s
HEADING_MOVE_S = 2.0
#: the start of the heading hold left out (the arms settling after the move) and its end (the subject moving on), s
HEADING_SETTLE_S, HEADING_TAIL_S = 0.5, 0.2
#: the shortest heading hold: its window then keeps at least 0.3 s of samples
HEADING_MIN_S = HEADING_SETTLE_S + HEADING_TAIL_S + 0.3


class _HeadingPose:
    """The capture source of ``record --heading-pose``: its frames pass through unchanged, and as their capture
    clock passes the schedule (stance window, ``HEADING_MOVE_S`` to get into the heading pose, the hold) the
    operator's prompts are said; the capture starts after the hold. Timed, never reading stdin."""

    def __init__(self, net: Any, stance_s: float, hold_s: float, say: Callable[[str], None]) -> None:
        self._net, self._stance_s, self._hold_s, self._say = net, stance_s, hold_s, say
        self.t0: float | None = None
        self._cues: list[tuple[float, str]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._net, name)

    def frames(self, *args: Any, **kwargs: Any) -> Any:
        for frame in self._net.frames(*args, **kwargs):
            t = float(frame.frame_time_s)
            if self.t0 is None:
                self.t0 = t
                hold = t + self._stance_s + HEADING_MOVE_S
                self._cues = [
                    (t + self._stance_s + 0.05, f"heading pose: from the stance, lower both arms 60 deg towards your "
                     f"sides within {HEADING_MOVE_S:g} s; keep the rest of the body still"),
                    (hold, f"hold the heading pose still for {self._hold_s:g} s"),
                    (hold + self._hold_s, "heading pose done: perform")]
            while self._cues and t >= self._cues[0][0]:
                self._say(self._cues.pop(0)[1])
            yield frame

    def capture_start(self, first: Any) -> float:
        return float(first.frame_time_s) + self._stance_s + HEADING_MOVE_S + self._hold_s

    def window(self) -> tuple[float, float]:
        """The heading pose's settled window on the take's clock."""
        hold = self.t0 + self._stance_s + HEADING_MOVE_S
        return hold + HEADING_SETTLE_S, hold + self._hold_s - HEADING_TAIL_S


def _cmd_record(args: argparse.Namespace) -> int:
    from orient2_core.body.stance import stance_pose
    from orient2_core.formats.bvh import read_bvh
    from orient2_core.host.capture import Capture, StatusLine, record
    from orient2_core.host.source import open_source

    if args.seconds is not None and not args.seconds > 0:
        raise Orient2Error(f"--seconds must be positive, got {args.seconds}")
    if not args.stance > 0:
        raise Orient2Error(f"--stance must be positive, got {args.stance}")
    if args.heading_pose is not None and not args.heading_pose >= HEADING_MIN_S:
        raise Orient2Error(f"--heading-pose must be at least {HEADING_MIN_S:g} s, got {args.heading_pose:g}")
    anim = read_bvh(args.skeleton)
    stance = None if args.stance_frame is None else stance_pose(anim.skeleton, anim, args.stance_frame)
    plugins = vmc_plugins(args)
    with open_source(args.port, timeout_s=args.timeout) as net:
        ids = None
        if not args.map:
            ids = sorted(d.address for d in net.discover()) or None
        mapping = _mapping_for(args.skeleton, args.map, anim.skeleton, ids, vmc=_is_vmc(args.port))

        def prompt(line: str) -> None:
            print(line, file=sys.stderr, flush=True)

        if args.seconds is not None:
            _warn_short_batteries(net, sorted(mapping.device_ids), args.stance + args.seconds, prompt)

        capture = Capture(sorted(mapping.device_ids), args.rate, skeleton=anim.skeleton, mapping=mapping,
                          stance=stance, plugins=plugins, meters_per_unit=_meters_per_unit(args, anim.skeleton))
        source = net if args.heading_pose is None else _HeadingPose(net, args.stance, args.heading_pose, prompt)
        try:
            summary = record(source, capture, args.out, stance_s=args.stance, seconds=args.seconds,
                             capture_start=getattr(source, "capture_start", None), timeout_s=args.timeout,
                             status=StatusLine(), say=prompt, overwrite=args.overwrite)
        finally:
            capture.close()
    print(summary.describe())
    _report_plugins(summary.plugins)
    rc = 130 if summary.interrupted and args.seconds is not None else 0
    if isinstance(source, _HeadingPose):
        from orient2_core.body.bake import journal_heading
        from orient2_core.errors import MappingError

        try:
            _say_heading(journal_heading(args.out, source.window(), skeleton=anim.skeleton, mapping=mapping,
                                         stance=stance))
        except MappingError as exc:  # the take is kept, calibrated from the stance alone
            print(f"orient2: heading pose not usable: {exc}; the take keeps the stance's calibration (heading "
                  "north)", file=sys.stderr)
            rc = rc or 1
    return rc


def _warn_short_batteries(net: Any, ids: Sequence[int], planned_s: float, say: Callable[[str], None]) -> None:
    """One line per device whose battery will not last a capture of ``planned_s`` (devices without a gauge, or
    that do not answer, are left to the capture to report)."""
    from orient2_core.errors import LinkError
    from orient2_core.host.network import Network

    for device in ids:
        try:
            left = net.capture_left_s(device, net.status(device) if isinstance(net, Network) else None)
        except LinkError:
            continue
        if left is not None and left < planned_s:
            say(f"device {device}: battery will not last the planned {planned_s / 60:.1f} min take "
                f"({left / 60:.0f} min left in a capture)")


def _cmd_basestation(args: argparse.Namespace) -> int:
    import signal

    from orient2_core.link.basestation import Basestation, simulated_network

    joints = None
    if args.motion:
        from orient2_core.body.mapping import suggest_mapping
        from orient2_core.errors import MappingError
        from orient2_core.formats.bvh import read_bvh

        try:
            joints = list(suggest_mapping(read_bvh(args.motion).skeleton).joints.values())
        except MappingError as exc:
            print(f"basestation: no 15-device layout for {args.motion} ({exc}); using its moving joints",
                  file=sys.stderr)
    net = simulated_network(args.simulate, motion=args.motion, joints=joints, loss=args.loss, burst_len=args.burst,
                            seed=args.seed, eeprom_dir=args.eeprom_dir, charge=args.charge,
                            clock_start_us=args.clock_start_us)
    if args.miscalibrate is not None:
        from orient2_core.device.sensor_calibration import miscalibrate
        from orient2_core.errors import DeviceError

        if not args.motion:
            raise DeviceError("--miscalibrate needs firmware devices: give --motion")
        for address, device in net.devices.items():  # errors the devices' EEPROM calibration does not know
            miscalibrate(device.source, args.miscalibrate * 1000 + address)
    station = Basestation(net, clock_start_us=args.clock_start_us)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: station.shutdown())
    print(station.path, flush=True)
    source = f"driven by {args.motion}" if args.motion else "replaying known orientations"
    print(f"basestation: {args.simulate} simulated devices {source}, loss {args.loss:g}, serving on {station.path}"
          " (Ctrl-C to stop)", file=sys.stderr, flush=True)
    try:
        station.serve_forever()
    finally:
        station.close()
    print(f"basestation: stopped; {station.stats}", file=sys.stderr)
    return 0


def _charge_arg(text: str) -> float | dict[int, float]:
    """``--charge``: ``0.3`` for every device, or ``0.9,3=0.2`` (the rest, then per device id)."""
    if "=" not in text:
        return float(text)
    charge: dict[int, float] = {}
    for part in text.split(","):
        device, _, value = part.rpartition("=")
        charge[int(device) if device else 0] = float(value)
    return charge


def _cmd_devices(args: argparse.Namespace) -> int:
    from orient2_core.errors import LinkError
    from orient2_core.host.source import open_network

    with open_network(args.port, timeout_s=args.timeout) as net:
        devices = net.discover(args.window_ms)
        if net.stale_capture_stopped:
            print(f"stopped a capture an earlier host left running on {args.port}", file=sys.stderr)
        if not devices:
            raise LinkError(f"no devices answered on {args.port}")
        print(f"{'id':>3}  {'serial':>10}  {'firmware':>8}  {'battery':>8}  {'charge':>6}  {'left idle':>9}  "
              f"{'left capt.':>10}  {'link':>4}  config")
        statuses = net.statuses(d.address for d in devices)  # pipelined: one radio exchange each, not one round trip
        configs = net.configs(d.address for d in devices)
        for d in devices:
            status = statuses[d.address]
            config = " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                              for k, v in configs[d.address].items())
            charge = "?" if status.charge is None else f"{status.charge:.0%}"
            print(f"{d.address:>3}  {d.serial:>10x}  {d.firmware_version >> 8:>5}.{d.firmware_version & 0xFF:<2}  "
                  f"{status.battery_mv / 1e3:>7.2f}V  {charge:>6}  {_duration(status.time_left_s):>9}  "
                  f"{_duration(status.capture_left_s):>10}  {status.link_quality:>4}  {config}")
    return 0


def _duration(seconds: float | None) -> str:
    """``1h05`` / ``42 min`` / ``?`` for a time left."""
    if seconds is None:
        return "?"
    minutes = int(seconds // 60)
    return f"{minutes // 60}h{minutes % 60:02d}" if minutes >= 60 else f"{minutes} min"


def _cmd_sleep(args: argparse.Namespace) -> int:
    from orient2_core.errors import LinkError
    from orient2_core.host.source import open_network

    with open_network(args.port, timeout_s=args.timeout) as net:
        ids = args.devices or [d.address for d in net.discover()]
        if not ids:
            raise LinkError(f"no devices answered on {args.port}")
        net.sleep(ids, wor_interval_ms=args.wor_ms)
    print(f"asleep: devices {' '.join(map(str, ids))} (polling for a wake every {args.wor_ms} ms; "
          f"orient2 wake --port {args.port} --devices {' '.join(map(str, ids))})")
    return 0


def _cmd_wake(args: argparse.Namespace) -> int:
    from orient2_core.host.source import open_network

    with open_network(args.port, timeout_s=args.timeout) as net:
        latency = net.wake(args.devices)
    for device, seconds in latency.items():
        print(f"device {device}: awake after {seconds * 1e3:.0f} ms")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from orient2_core.errors import DeviceError
    from orient2_core.host.calibration import ConsoleOperator, LinkDeviceAccess, LinkSimulatedOperator, run_procedure
    from orient2_core.host.source import open_network

    if not args.simulated_operator and not sys.stdin.isatty():
        raise DeviceError("calibrate prompts an operator on the terminal, but stdin is not a terminal "
                          "(with an emulated basestation, pass --simulated-operator)")
    with open_network(args.port, timeout_s=args.timeout) as net:
        access = LinkDeviceAccess(net, args.device)
        operator = (LinkSimulatedOperator(net, args.device, args.seed) if args.simulated_operator
                    else ConsoleOperator())
        nominal = access.nominal_calibration()
        # progress: the step lines only; the result (residuals, EEPROM written) is printed once, below
        result = run_procedure(access, operator, write=not args.dry_run,
                               progress=lambda line: line.startswith("[") and print(line, file=sys.stderr, flush=True))
    units = {"gyro": "rad/s", "accel": "m/s²", "mag": "µT"}
    print(f"device {args.device}: calibration {'estimated (not written)' if args.dry_run else 'written to EEPROM'}")
    print(f"{'sensor':<6} {'axis':<4} {'offset (counts)':>15} {'scale (unit/count)':>19} {'vs datasheet':>12} "
          f"{'misalignment row':>28}")
    for name, unit in units.items():
        cal, nom = getattr(result.calibration, name), getattr(nominal, name)
        for k, axis in enumerate("XYZ"):
            row = " ".join(f"{v:+.4f}" for v in cal.misalignment[k])
            print(f"{name:<6} {axis:<4} {cal.offset_counts[k]:>15.2f} {cal.scale[k]:>12.4e} {unit:<6} "
                  f"{cal.scale[k] / nom.scale[k]:>12.4f} {row:>28}")
    r = result.residuals
    print(f"residuals: |a| - g RMS {r['accel_norm_rms_m_s2']:.4f} m/s² (static), |m| - B RMS "
          f"{r['mag_norm_rms_ut']:.3f} µT (all steps), gyro bias left at rest "
          f"{np.degrees(r['gyro_rest_bias_rad_s']):.4f} °/s, turn angles {r['turn_angles_deg']} °")
    return 0


def _cmd_stream(args: argparse.Namespace) -> int:
    import json
    import time

    from orient2_core.errors import LinkError
    from orient2_core.host.source import open_source

    plugins = vmc_plugins(args)
    if plugins and not args.skeleton:
        raise Orient2Error("--vmc and --log pose the frames: give --skeleton (and --map unless the layout is "
                         "suggested)")
    capture = None
    with open_source(args.port, timeout_s=args.timeout) as net:
        from orient2_core.host.capture import StatusLine  # once the port is ours (a busy one is refused at once)

        status = None if args.quiet else StatusLine()
        ids = args.devices or [d.address for d in net.discover()]
        if not ids:
            raise LinkError(f"no devices answered on {args.port}")
        net.start(ids, rate_hz=args.rate)
        interrupted, failure = False, None
        try:
            shown_s = time.monotonic()
            frames_seen, shown_frames = 0, 0
            if plugins:
                capture = _posing_capture(args, ids, plugins)
            for frame in net.frames(seconds=args.seconds):
                frames_seen += 1
                if capture is not None:
                    for event in capture.feed([frame]):
                        if event.kind in ("calibrated", "calibration_failed"):
                            print(f"{event.text}; posing for {', '.join(capture.plugins.handled)}"
                                  if event.kind == "calibrated" else event.text, file=sys.stderr, flush=True)
                while not net.power_events.empty():  # a low battery or a brown-out: one line each
                    event = net.power_events.get_nowait()
                    if event.kind != "reading":
                        print(event.describe(), file=sys.stderr, flush=True)
                now = time.monotonic()
                if now - shown_s >= 1.0 and status is not None:
                    s = net.stats()
                    status.show(f"{frames_seen} frames  {(frames_seen - shown_frames) / (now - shown_s):6.1f} Hz  "
                                f"loss {s.loss_fraction:.2%}  latency p50 {s.latency_ms['p50']} ms", force=True)
                    shown_s, shown_frames = now, frames_seen
        except KeyboardInterrupt:
            interrupted = True  # Ctrl-C ends the capture early; the summary still follows
        except LinkError as exc:
            failure = exc  # report what did arrive, then the error
        finally:
            if capture is not None:
                report = capture.plugin_report()
                capture.close()
                _report_plugins(report)
        stats = net.stats() if net.error is not None or failure is not None else net.stop()
    if status is not None:
        status.end()
    if args.json:
        print(json.dumps(stats.as_dict()))
    else:
        lat = stats.latency_ms
        print(f"devices {list(stats.devices)} at {stats.rate_hz:g} Hz: {stats.frames_received}/"
              f"{stats.frames_expected} frames, sample loss {stats.loss_fraction:.3%}, sync misses "
              f"{stats.sync_misses}, latency p50 {lat['p50']} ms p99 {lat['p99']} ms max {lat['max']} ms")
    if failure is not None:
        raise failure
    return 130 if interrupted else 0


def _posing_capture(args: argparse.Namespace, ids: Sequence[int], plugins: list):
    """A capture engine (no take) that calibrates from the first ``--stance`` seconds (the subject holds the
    skeleton's rest pose, or ``--stance-frame``) and then hands every frame, posed, to ``plugins``."""
    from orient2_core.body.stance import stance_pose
    from orient2_core.errors import LinkError
    from orient2_core.formats.bvh import read_bvh
    from orient2_core.host.capture import Capture

    anim = read_bvh(args.skeleton)
    mapping = _mapping_for(args.skeleton, args.map, anim.skeleton, ids, vmc=_is_vmc(args.port))
    missing = sorted(set(mapping.device_ids) - set(ids))
    if missing:
        raise LinkError(f"mapped device(s) {missing} are not streamed (streaming {list(ids)})")
    stance = None if args.stance_frame is None else stance_pose(anim.skeleton, anim, args.stance_frame)
    capture = Capture(ids, args.rate, skeleton=anim.skeleton, mapping=mapping, stance=stance, plugins=plugins,
                      meters_per_unit=_meters_per_unit(args, anim.skeleton))
    capture.begin_stance(args.stance)
    print(f"stand still in the stance pose for {args.stance:g} s", file=sys.stderr, flush=True)
    return capture


def _add_plugin_arguments(p: argparse.ArgumentParser) -> None:
    """``--vmc``, ``--log`` and ``--meters-per-unit``: where each posed frame goes live."""
    p.add_argument("--vmc", action="append", metavar="HOST:PORT",
                   help="stream each posed frame to a VMC receiver (VSeeFace, EVMC4U, VRM4U, ...; they listen on "
                   "39539); repeatable")
    p.add_argument("--log", metavar="PATH", help="write each posed frame as a JSON line to PATH (- for stdout)")
    p.add_argument("--meters-per-unit", type=float,
                   help="the skeleton's unit in metres for --vmc (default: scaled to a 1.70 m subject)")


def _add_link_arguments(p: argparse.ArgumentParser) -> None:
    """``--port`` and ``--timeout``, the same for every sub-command that talks to a basestation."""
    p.add_argument("--port", required=True, help="serial device path or pyserial URL, or vmc://HOST:PORT to "
                   "listen for a VMC sender (SlimeVR Server, mocopi, phone apps)")
    p.add_argument("--timeout", type=_positive, default=2.0,
                   help="seconds to wait for each answer or frame before the link counts as lost (default 2)")


def _build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="orient2", description="Orient-2 motion capture: simulate, capture, calibrate, bake and convert BVH/USD.")
    parser.add_argument("--version", action="version", version=f"orient2 {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("info", help="joints, frames, frame rate and duration of a BVH or USD file")
    p.add_argument("file")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("convert", help="convert BVH/USD to BVH/USD, re-ordering, scaling or resampling")
    p.add_argument("input")
    p.add_argument("output", help="target file; the format follows the extension (.bvh .usd .usda .usdc)")
    p.add_argument("--order", default="ZXY", type=str.upper, choices=EULER_ORDERS,
                   help="BVH rotation channel order (default ZXY, MotionBuilder's)")
    p.add_argument("--scale", type=_positive, default=1.0,
                   help="multiply every length, > 0 (e.g. 2.54 for inches to cm)")
    p.add_argument("--fps", type=_rate_hz, help="resample to this frame rate by slerp, 1-1000 Hz (default: keep "
                   "the source's)")
    p.add_argument("--precision", type=_integer(0, 12), default=6, help="decimals written in BVH, 0-12 (default 6)")
    p.add_argument("--meters-per-unit", type=_positive, help="USD metersPerUnit (default: chosen from the "
                   "skeleton's height, docs/units.md: about 25 units tall -> CMU units, 170 -> cm, 1.7 -> m)")
    p.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    p.set_defaults(func=_cmd_convert)

    p = sub.add_parser("bake", help="bake a take journal to BVH or USD (calibration, posing, slerp resampling)")
    p.add_argument("take")
    p.add_argument("--to", required=True, help="output file: .bvh .usd .usda .usdc")
    p.add_argument("--fps", type=_rate_hz, help="output frame rate, 1-1000 Hz, e.g. 24, 30, 60, 120 (default: the "
                   "take's rate)")
    p.add_argument("--order", default="ZXY", type=str.upper, choices=EULER_ORDERS,
                   help="BVH rotation channel order (default ZXY, MotionBuilder's)")
    p.add_argument("--map", help="re-bake with this mapping file (re-calibrates from the take's stance window)")
    p.add_argument("--recalibrate", action="store_true",
                   help="ignore the take's calibrations and calibrate again from its stance window")
    p.add_argument("--no-root-motion", action="store_true",
                   help="keep the root at its stance position (default: the body travels by its foot contacts)")
    p.add_argument("--no-tilt", action="store_true", help="keep the lean the body's accelerations leave in the "
                   "devices' filters (default: taken off by the root's path when the take says its devices ran the "
                   "default on-board filter)")
    p.add_argument("--align", action="store_true", help="stay aligned: correct segments' heading drift from the "
                   "knees' hinge constraint (off by default: it splits a disturbed segment's error with its "
                   "neighbour; bench/README.md, drift)")
    p.add_argument("--meters-per-unit", type=_positive, help="USD metersPerUnit (default: chosen from the "
                   "skeleton's height, docs/units.md)")
    p.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    p.add_argument("--rig", metavar="CHARACTER", help="retarget onto this character's skeleton (.bvh .usd .usda "
                   ".usdc): its names, proportions, rest pose and units (docs/retarget.md)")
    p.add_argument("--bone-map", metavar="PRESET|MAP.json", help="the character's bones by role: a preset ("
                   "mixamo, rigify, ue5, vrm, unity, cmu, daz, biped, humanik, ...) or a bone-map file (default: "
                   "found from the names, else the shape)")
    p.add_argument("--allow-partial", action="store_true",
                   help="with --rig, accept a character missing some body parts (their bones follow their parents)")
    p.set_defaults(func=_cmd_bake)

    p = sub.add_parser("demo", help="the main job: 15 simulated devices wear a CMU clip, captured through the "
                       "emulated basestation, baked to BVH and USD, compared with the clip")
    p.add_argument("--clip", default=str(DEMO_CLIP), help="BVH clip to use (default: the shipped CMU clip)")
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--loss", type=_probability, default=0.01, help="radio packet loss probability in [0, 1) "
                   "(default 0.01)")
    p.add_argument("--seed", type=_integer(0), default=0, help="random seed of the simulation (default 0)")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("simulate", help="record a take from simulated devices worn by a BVH clip, through the "
                       "whole chain (devices, radio, emulated basestation, pyserial, host)")
    p.add_argument("--bvh", required=True, help="the clip the simulated subject performs")
    p.add_argument("--map", help="device->joint mapping file (default: beside the clip, else the 15-device layout)")
    p.add_argument("--out", required=True, help="take journal to write")
    p.add_argument("--loss", type=_probability, default=0.01, help="radio packet loss probability in [0, 1) "
                   "(default 0.01)")
    p.add_argument("--seed", type=_integer(0), default=0, help="random seed of the simulation (default 0)")
    p.add_argument("--stance", type=_positive, default=2.0, help="stance window, s, before the clip (default 2)")
    p.add_argument("--paced", action="store_true", help="run the emulator in real time (default: as fast as it can)")
    p.add_argument("--heading-pose", type=float, metavar="S", help="after the stance, hold the heading pose (arms "
                   "lowered 60 deg) this long: the heading and every strap's yaw are estimated from the two poses")
    p.add_argument("--facing", type=float, default=0.0, metavar="DEG",
                   help="compass bearing the simulated subject faces (default 0: north)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing take")
    p.add_argument("--quiet", action="store_true", help="no prompts or live status line")
    _add_plugin_arguments(p)
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("record", help="capture a take from a basestation: stance window, then frames into a "
                       "crash-safe journal, live status, Ctrl-C stops cleanly")
    _add_link_arguments(p)
    p.add_argument("--skeleton", required=True, help="BVH file whose skeleton the devices are worn on")
    p.add_argument("--map", help="device->joint mapping file (default: beside the skeleton, else the suggested "
                   "layout on the devices found, whatever their count)")
    p.add_argument("--out", required=True, help="take journal to write")
    p.add_argument("--seconds", type=_positive, help="capture length after the stance window (default: until "
                   "Ctrl-C)")
    p.add_argument("--stance", type=_positive, default=3.0, help="stance window, s (default 3)")
    p.add_argument("--stance-frame", type=_integer(0), help="stance pose = this frame of the skeleton file "
                   "(default: its rest pose)")
    p.add_argument("--rate", type=_rate_hz, default=64.0, help="TDMA frame rate, 1-1000 Hz (default 64)")
    p.add_argument("--heading-pose", type=_positive, metavar="S", help="after the stance, lower both arms 60 deg "
                   f"and hold that this long (at least {HEADING_MIN_S:g} s; prompted, timed): the subject's heading "
                   "and every strap's yaw are estimated from the two poses and journalled for the bake")
    p.add_argument("--overwrite", action="store_true", help="replace an existing take")
    _add_plugin_arguments(p)
    p.set_defaults(func=_cmd_record)

    p = sub.add_parser("basestation", help="emulate a basestation with simulated devices on a pseudo-terminal")
    p.add_argument("--simulate", type=_device_id, required=True, metavar="N",
                   help="number of simulated devices, 1-254")
    p.add_argument("--motion", help="BVH clip driving the devices (default: replay known orientations)")
    p.add_argument("--loss", type=_probability, default=0.0, help="radio packet loss probability in [0, 1) "
                   "(default 0)")
    p.add_argument("--burst", type=_at_least_one, default=1.0,
                   help="mean loss burst length, packets, >= 1 (default 1: independent)")
    p.add_argument("--seed", type=_integer(0), default=0, help="random seed of the simulation (default 0)")
    p.add_argument("--eeprom-dir", help="keep the simulated devices' EEPROM images (with --motion) and battery "
                   "states here; a later run resumes their charge")
    p.add_argument("--charge", type=_charge_arg, metavar="FRACTION",
                   help="start the devices' cells at this charge, 0..1, e.g. 0.3, or 0.9,3=0.2 for device 3 at 20 %% "
                   "and the rest at 90 %% (default: the state kept in --eeprom-dir, else full)")
    p.add_argument("--miscalibrate", type=_integer(0), metavar="SEED",
                   help="inject sensor errors (gain ±10 %%, offset ±5 %% of the ADC span, seeded) the devices' "
                   "stored calibration does not know, for `orient2 calibrate` to recover (with --motion)")
    p.add_argument("--clock-start-us", type=_integer(0, 2**32 - 1), default=0, metavar="US",
                   help="test aid: every capture clock and device clock starts at this many µs, e.g. 4292967296 "
                   "(3 s before the u32 wrap at 2^32) to see a capture cross the wrap at once (default 0)")
    p.set_defaults(func=_cmd_basestation)

    p = sub.add_parser("devices", help="discover the devices behind a basestation: ids, firmware, config, battery "
                       "(charge, voltage, time left idle and in a capture)")
    _add_link_arguments(p)
    p.add_argument("--window-ms", type=_integer(1, 65535), default=200,
                   help="discovery window, 1-65535 ms (default 200 ms)")
    p.set_defaults(func=_cmd_devices)

    p = sub.add_parser("sleep", help="put devices to sleep over the radio (they poll for a wake and answer "
                       "nothing else, discovery included)")
    _add_link_arguments(p)
    p.add_argument("--devices", type=int, nargs="+", help="device ids (default: all discovered)")
    p.add_argument("--wor-ms", type=int, default=500,
                   help="wake-on-radio polling interval, ms: the longest wake latency (default 500)")
    p.set_defaults(func=_cmd_sleep)

    p = sub.add_parser("wake", help="wake sleeping devices over the radio and report each one's wake latency")
    _add_link_arguments(p)
    p.add_argument("--devices", type=int, nargs="+", required=True, help="device ids")
    p.set_defaults(func=_cmd_wake)

    p = sub.add_parser("calibrate", help="calibrate a device's sensors: prompts the operator through static faces, "
                       "turns and a tumble, estimates scale/offset/misalignment and writes them to its EEPROM")
    _add_link_arguments(p)
    p.add_argument("--device", type=_device_id, required=True, help="the device's id (address, 1-254)")
    p.add_argument("--simulated-operator", action="store_true",
                   help="emulated basestation only: its scripted operator moves the emulated device")
    p.add_argument("--seed", type=_integer(0), default=0,
                   help="seed of the simulated operator's imperfections (default 0)")
    p.add_argument("--dry-run", action="store_true", help="estimate and show, do not write the EEPROM")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("stream", help="capture from a basestation and report rate, loss and latency")
    _add_link_arguments(p)
    p.add_argument("--seconds", type=_positive, default=10.0, help="capture duration, s, > 0 (default 10)")
    p.add_argument("--rate", type=_rate_hz, default=64.0, help="TDMA frame rate, 1-1000 Hz (default 64)")
    p.add_argument("--devices", type=_device_id, nargs="+",
                   help="device ids (1-254) in slot order (default: all discovered)")
    p.add_argument("--json", action="store_true", help="print one JSON object with the link statistics")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--skeleton", help="BVH file whose skeleton the frames are posed on (needed by --vmc/--log)")
    p.add_argument("--map", help="device->joint mapping file (default: beside the skeleton, else suggested; VMC "
                   "sources: each bone on its joint)")
    p.add_argument("--stance", type=float, default=2.0, help="with --skeleton: the first seconds calibrate "
                   "(default 2)")
    p.add_argument("--stance-frame", type=int, help="stance pose = this frame of the skeleton file (default: its "
                   "rest pose)")
    _add_plugin_arguments(p)
    p.set_defaults(func=_cmd_stream)

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a refused argument (one line already printed, status 2) or --help/--version
        return int(exc.code or 0)
    # SIGTERM and a closed terminal stop a command as Ctrl-C does (basestation installs its own handlers)
    previous = _stop_cleanly_on(signal.SIGTERM, signal.SIGHUP) if args.command != "basestation" else {}
    try:
        return _run(args)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run(args: argparse.Namespace) -> int:
    import warnings

    take = Path(args.out) if args.command in ("record", "simulate") else None
    take_before = take.stat().st_mtime_ns if take is not None and take.exists() else None
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            _refuse_existing_output(args)
            return int(args.func(args) or 0)
        except KeyboardInterrupt:
            print("orient2: interrupted", file=sys.stderr)
            return 130
        except Orient2Error as exc:
            written = take is not None and take.exists() and take.stat().st_mtime_ns != take_before
            partial = _partial_take(take) if written else ""
            print(f"orient2: error: {one_line(exc)}{partial}", file=sys.stderr)
            return 1
        except Exception as exc:  # anything else is a bug: show it as one
            traceback.print_exc()
            print(f"orient2: internal error (a bug, please report it with the traceback above): "
                  f"{type(exc).__name__}: {exc}", file=sys.stderr)
            return INTERNAL_ERROR


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _stop_cleanly_on(*signals: signal.Signals) -> dict:
    """These signals end a command as Ctrl-C does (a capture is stopped, its take closed and summarised); returns
    the handlers they had."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, _interrupt) for sig in signals}


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: object = None, line: str | None = None) -> None:
    """A warning is one line for a user ("orient2: warning: ..."), not Python's two with the source line."""
    print(f"orient2: warning: {one_line(message)}", file=sys.stderr)


def _partial_take(path: Path) -> str:
    """After a failed capture: what the journal kept and where (empty when it kept nothing)."""
    import warnings

    from orient2_core.body.take import read_take

    if not path.exists():
        return ""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            kept = read_take(path)
    except Orient2Error:
        return f"; the partial take {path} could not be read back"
    if not kept.n_frames:
        return f"; {path} holds no frame"
    span_s = kept.n_frames / kept.rate_hz
    return (f"; partial take kept: {path} ({kept.n_frames} frames, {span_s:.1f} s; bake it with "
            f"orient2 bake {path} --to OUT.bvh)")


#: The argument naming each command's output file; ``demo`` refreshes its own folder and is not listed.
_OUTPUT_ARGUMENT = {"convert": "output", "bake": "to", "record": "out", "simulate": "out"}


def _refuse_existing_output(args: argparse.Namespace) -> None:
    """One overwrite policy for every command that writes a file: an existing output is replaced only with
    ``--overwrite``, and the refusal (``files.check_overwrite``) names it, before any work is done."""
    from orient2_core.files import check_overwrite

    name = _OUTPUT_ARGUMENT.get(args.command)
    if name is not None and getattr(args, name, None):
        check_overwrite(getattr(args, name), bool(getattr(args, "overwrite", False)))


if __name__ == "__main__":
    sys.exit(main())
