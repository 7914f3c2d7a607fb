"""Operators: every button of the Orient-2 panels, each usable from Python as ``bpy.ops.orient2.<name>(...)``.

Each operator is a thin call into :mod:`orient2_core` (formats) or this add-on's bpy glue; core errors become
one clear report and ``{'CANCELLED'}``. Every operator has a ``poll()``: greyed out, with the reason as its
tooltip (``poll_message_set``), whenever it cannot run. The defaults show the take: baking makes the take's
Action the one the rig plays and sets the scene's rate and range to it, and exports cover that range
(:mod:`.export`).
"""

import traceback
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from orient2_core.body import mapping as core_mapping
from orient2_core.body import take as core_take
from orient2_core.errors import LinkError, Orient2Error
from orient2_core.formats import exporters

from . import action, armature, character, export, live

__all__ = ["CLASSES"]


_scene_rate_hz = export.scene_rate_hz


def _set_scene_rate(scene: bpy.types.Scene, rate_hz: float) -> None:
    fps = max(1, round(rate_hz))
    scene.render.fps = fps
    scene.render.fps_base = fps / rate_hz


NO_RIG = "no rig: import a BVH or pick an armature in the Skeleton panel"


def _find_rig(context: bpy.types.Context) -> bpy.types.Object | None:
    scene = getattr(context, "scene", None)
    obj = scene.orient2.armature if scene is not None else None
    active = getattr(context, "active_object", None)
    if obj is None and active is not None and active.type == "ARMATURE":
        obj = active
    return obj


def _rig(context: bpy.types.Context) -> bpy.types.Object:
    obj = _find_rig(context)
    if obj is None:
        raise armature.AddonError(NO_RIG)
    return obj


def _cannot(cls, why: str) -> bool:
    """False with ``why`` as the greyed-out button's tooltip."""
    cls.poll_message_set(why)
    return False


def _poll_object_mode(cls, context: bpy.types.Context) -> bool:
    if context.mode != "OBJECT":
        return _cannot(cls, "switch to Object Mode first")
    return True


def _poll_rig(cls, context: bpy.types.Context, *, object_mode: bool = True) -> bool:
    if _find_rig(context) is None:
        return _cannot(cls, NO_RIG)
    return not object_mode or _poll_object_mode(cls, context)


def _poll_streaming(cls, context: bpy.types.Context) -> bool:
    session = live.current()
    if session is None or session.status != "streaming":
        return _cannot(cls, "not streaming: Connect first")
    return True


def _poll_mapped_rig(cls, context: bpy.types.Context) -> bool:
    obj = _find_rig(context)
    if obj is None:
        return _cannot(cls, NO_RIG)
    if not len(obj.orient2_mapping):
        return _cannot(cls, f"rig {obj.name!r} has no mapping: Auto-map or add rows in the Mapping panel")
    return True


class _DropImporter(ImportHelper):
    """An importer that runs in Object Mode, and at once for a file dropped onto the viewport (its path already
    set by the file handler); else it opens the file browser."""

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_object_mode(cls, context)

    def invoke(self, context: bpy.types.Context, _event) -> set[str]:
        if self.properties.is_property_set("filepath") and self.filepath:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


class _Reporting:
    """Runs ``self.run(context)`` and turns our errors (:class:`Orient2Error`) into a report instead of a
    traceback; anything else is a bug: its traceback goes to the console and the report says so."""

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            message = self.run(context)
        except Orient2Error as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:
            traceback.print_exc()
            self.report({"ERROR"}, f"internal error (a bug, please report it with the traceback in the system "
                                   f"console): {type(exc).__name__}: {exc}")
            return {"CANCELLED"}
        if message:
            self.report({"INFO"}, message)
        return {"FINISHED"}


class ORIENT2_OT_import_bvh(_Reporting, _DropImporter, bpy.types.Operator):
    """Build an armature from a BVH file's skeleton (bones named as joints), optionally with its motion"""

    bl_idname = "orient2.import_bvh"
    bl_label = "Import BVH as Rig"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads a plain set)

    filename_ext = ".bvh"
    filter_glob: StringProperty(default="*.bvh", options={"HIDDEN"})
    scale: FloatProperty(name="Scale", default=1.0, min=1e-6, description="Armature units per BVH unit")
    with_motion: BoolProperty(name="Bake motion", default=True, description="Bake the file's motion to an Action")
    set_scene_rate: BoolProperty(name="Set scene rate", default=True,
                                 description="Set the scene frame rate and range to the clip's")

    def run(self, context: bpy.types.Context) -> str:
        anim = exporters.read_animation(self.filepath)
        name = Path(self.filepath).stem
        obj = armature.build_armature(context, anim.skeleton, name, self.scale)
        context.scene.orient2.armature = obj
        if self.with_motion:
            bake_into_rig(context, obj, anim, name, push_to_nla=False, set_scene_rate=self.set_scene_rate)
        return f"{name}: {len(anim.skeleton)} bones, {anim.n_frames} frames at {anim.rate_hz:g} Hz"


def bake_into_rig(context: bpy.types.Context, obj: bpy.types.Object, anim, name: str, *, push_to_nla: bool = False,
                  set_scene_rate: bool = True) -> bpy.types.Action:
    """Bake ``anim`` into one Action on ``obj``, the one the rig plays, from the scene's first frame; with
    ``set_scene_rate`` the scene's rate is the take's and its range the whole take, else the take is keyed at the
    scene's rate (real time kept)."""
    scene = context.scene
    if set_scene_rate:
        _set_scene_rate(scene, anim.rate_hz)
    step = _scene_rate_hz(scene) / anim.rate_hz
    act = action.bake_animation(obj, anim, name, frame_start=scene.frame_start, frame_step=step,
                                push_to_nla=push_to_nla)
    if set_scene_rate:
        scene.frame_end = scene.frame_start + round((anim.n_frames - 1) * step)
    return act


class ORIENT2_OT_import_take(_Reporting, _DropImporter, bpy.types.Operator):
    """Import a take journal: bake it onto the rig (or, with no rig, onto a new armature of the take's skeleton)
    as the Action the rig plays, and list it under Takes"""

    bl_idname = "orient2.import_take"
    bl_label = "Import Orient-2 Take"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads a plain set)

    filename_ext = core_take.SUFFIX
    filter_glob: StringProperty(default=f"*{core_take.SUFFIX}", options={"HIDDEN"})
    scale: FloatProperty(name="Scale", default=1.0, min=1e-6,
                         description="Armature units per take unit, for a new armature (no rig picked)")

    def run(self, context: bpy.types.Context) -> str:
        path = Path(self.filepath)
        anim = character.read_take_or_clip(str(path))[0]
        obj = _find_rig(context)
        if obj is None:
            obj = armature.build_armature(context, anim.skeleton, path.stem, self.scale)
            context.scene.orient2.armature = obj
        _add_take(context, path)
        act = bake_into_rig(context, obj, anim, path.stem)
        return f"baked {anim.n_frames} frames into Action {act.name!r} on {obj.name!r}"


class ORIENT2_OT_bake_file(_Reporting, ImportHelper, bpy.types.Operator):
    """Bake a recorded or converted take (BVH or USD) onto the rig as one Action named after the take"""

    bl_idname = "orient2.bake_file"
    bl_label = "Bake Take to Action"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads a plain set)

    filter_glob: StringProperty(default=";".join(f"*{s}" for s in (core_take.SUFFIX, *exporters.SUFFIXES)),
                                options={"HIDDEN"})
    push_to_nla: BoolProperty(name="Push to NLA", default=False,
                              description="Put the Action on a new NLA track instead of making it the active one")
    set_scene_rate: BoolProperty(name="Set scene rate", default=True,
                                 description="Set the scene frame rate and range to the take's")

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_rig(cls, context)

    def run(self, context: bpy.types.Context) -> str:
        obj = _rig(context)
        anim = character.read_take_or_clip(self.filepath)[0]
        act = bake_into_rig(context, obj, anim, Path(self.filepath).stem, push_to_nla=self.push_to_nla,
                            set_scene_rate=self.set_scene_rate)
        return f"baked {anim.n_frames} frames into Action {act.name!r}"


class ORIENT2_OT_export(_Reporting, ExportHelper, bpy.types.Operator):
    """Export the rig's animation over the scene's frame range: BVH or USD (orient2's writers) or FBX (Blender's)"""

    bl_idname = "orient2.export"
    bl_label = "Export Animation"

    filename_ext = ""
    filter_glob: StringProperty(default="*.bvh;*.usd;*.usda;*.usdc;*.fbx", options={"HIDDEN"})
    format: EnumProperty(name="Format", items=[("BVH", "BVH", ""), ("USD", "USD", "UsdSkel (.usda/.usdc/.usd)"),
                                               ("FBX", "FBX", "Blender's FBX exporter, the rig's rest pose kept")],
                         default="BVH")

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_rig(cls, context)

    def check(self, context: bpy.types.Context) -> bool:
        wanted = {"BVH": ".bvh", "USD": ".usda", "FBX": ".fbx"}[self.format]
        path = Path(self.filepath)
        if path.suffix.lower() not in (exporters.USD_SUFFIXES if self.format == "USD" else (wanted,)):
            self.filepath = str(path.with_suffix(wanted))
            return True
        return False

    def run(self, context: bpy.types.Context) -> str:
        obj = _rig(context)
        self.check(context)
        scene = context.scene
        if self.format == "FBX":
            export.export_fbx(context, obj, self.filepath)
            return f"wrote frames {scene.frame_start}-{scene.frame_end} to {self.filepath}"
        anim = export.export_animation(scene, obj, self.filepath)
        return f"wrote {anim.n_frames} frames to {self.filepath}"


class ORIENT2_OT_refresh_ports(_Reporting, bpy.types.Operator):
    """List the serial ports this machine has now"""

    bl_idname = "orient2.refresh_ports"
    bl_label = "Refresh Ports"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        try:
            from serial.tools import list_ports  # noqa: F401
        except ImportError:
            return _cannot(cls, "pyserial is missing: reinstall the Orient-2 extension")
        return True

    def run(self, context: bpy.types.Context) -> str:
        from serial.tools import list_ports

        settings = context.scene.orient2
        settings.ports.clear()
        for info in sorted(list_ports.comports(), key=lambda p: p.device):
            item = settings.ports.add()
            item.name = info.device
            item.description = info.description or ""
        if settings.ports and settings.port not in settings.ports:
            settings.port = settings.ports[0].name
        return f"{len(settings.ports)} serial port(s)"


class ORIENT2_OT_mapping_add(_Reporting, bpy.types.Operator):
    """Add a device → bone row to the rig's mapping"""

    bl_idname = "orient2.mapping_add"
    bl_label = "Add Mapping"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads a plain set)

    device: bpy.props.IntProperty(name="Device", min=0)
    bone: StringProperty(name="Bone")

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_rig(cls, context, object_mode=False)

    def run(self, context: bpy.types.Context) -> str:
        obj = _rig(context)
        if self.bone and self.bone not in obj.pose.bones:
            raise armature.AddonError(f"rig {obj.name!r} has no bone {self.bone!r}")
        row = obj.orient2_mapping.add()
        row.device, row.bone = self.device, self.bone
        obj.orient2_mapping_index = len(obj.orient2_mapping) - 1
        return ""


class ORIENT2_OT_mapping_remove(_Reporting, bpy.types.Operator):
    """Remove the selected row of the rig's mapping"""

    bl_idname = "orient2.mapping_remove"
    bl_label = "Remove Mapping"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads a plain set)

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if not _poll_rig(cls, context, object_mode=False):
            return False
        obj = _find_rig(context)
        if not 0 <= obj.orient2_mapping_index < len(obj.orient2_mapping):
            return _cannot(cls, "no mapping row selected")
        return True

    def run(self, context: bpy.types.Context) -> str:
        obj = _rig(context)
        i = obj.orient2_mapping_index
        if not 0 <= i < len(obj.orient2_mapping):
            raise armature.AddonError("no mapping row selected")
        obj.orient2_mapping.remove(i)
        obj.orient2_mapping_index = max(0, i - 1)
        return ""


def _source_url(settings) -> str:
    """The port or URL the Source panel names; "" for the built-in simulator."""
    if settings.source == "SERIAL":
        if not settings.port:
            raise LinkError("pick a serial port (Refresh lists them)")
        return settings.port
    if settings.source == "URL":
        if not settings.url:
            raise LinkError("type a pyserial URL, e.g. socket://host:port, or vmc://0.0.0.0:39539 for a VMC sender")
        return settings.url
    return ""


class ORIENT2_OT_connect(_Reporting, bpy.types.Operator):
    """Open the basestation, discover the devices and start streaming (the rig follows once calibrated)"""

    bl_idname = "orient2.connect"
    bl_label = "Connect"

    url: StringProperty(name="URL", description="Serial path or pyserial URL (default: the Source panel's)")

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        session = live.current()
        if session is not None and session.status in ("streaming", "connecting"):
            return _cannot(cls, "already connected: Disconnect first")
        return True

    def run(self, context: bpy.types.Context) -> str:
        settings = context.scene.orient2
        url = self.url or _source_url(settings)
        if url:
            session = live.start(url, settings.rate_hz)
        else:
            session = live.start_simulator(settings.sim_devices, settings.rate_hz, settings.sim_clip)
        if settings.vmc_out:
            session.set_vmc(settings.vmc_host, settings.vmc_port)
        if context.screen is not None and context.screen.is_animation_playing:
            bpy.ops.screen.animation_cancel(restore_frame=False)  # playback fights the live pose
        if settings.armature is not None and len(settings.armature.orient2_mapping):
            session.set_rig(settings.armature)  # once connected (a failure shows in the panel)
        return f"connecting to {url or 'the built-in simulator'} (the panel shows the state)"


class ORIENT2_OT_disconnect(_Reporting, bpy.types.Operator):
    """Stop streaming and close the port (a take being recorded is closed and kept)"""

    bl_idname = "orient2.disconnect"
    bl_label = "Disconnect"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if live.current() is None:
            return _cannot(cls, "not connected")
        return True

    def run(self, context: bpy.types.Context) -> str:
        session = live.current()
        path = session.take_path if session is not None else None
        live.shutdown()
        if path is not None:
            _add_take(context, path)
        return "disconnected"


def _session() -> live.LiveSession:
    session = live.current()
    if session is None or session.status != "streaming":
        raise LinkError("not streaming: Connect first")
    return session


class ORIENT2_OT_use_rig(_Reporting, bpy.types.Operator):
    """Drive the rig from the live stream with its current mapping (and stored calibration)"""

    bl_idname = "orient2.use_rig"
    bl_label = "Drive Rig"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_streaming(cls, context) and _poll_mapped_rig(cls, context)

    def run(self, context: bpy.types.Context) -> str:
        session = _session()
        session.set_rig(_rig(context))
        for w in session.warnings:
            self.report({"WARNING"}, w)
        state = "calibrated" if session.calibration is not None else "calibrate to see it move"
        return f"driving {session.rig.name} ({state})"


class ORIENT2_OT_calibrate(_Reporting, bpy.types.Operator):
    """After a countdown, average the devices while the subject holds the rig's rest pose (the stance)"""

    bl_idname = "orient2.calibrate"
    bl_label = "Calibrate"

    countdown_s: FloatProperty(name="Countdown", default=3.0, min=0.0, unit="TIME_ABSOLUTE")
    window_s: FloatProperty(name="Window", default=1.0, min=0.05, unit="TIME_ABSOLUTE")

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if not (_poll_streaming(cls, context) and _poll_mapped_rig(cls, context)):
            return False
        session = live.current()
        if session.calibration_state:
            return _cannot(cls, "calibrating now")
        return True

    def run(self, context: bpy.types.Context) -> str:
        session = _session()
        if session.rig is None:
            session.set_rig(_rig(context))
        session.calibrate(self.countdown_s, self.window_s)
        return f"stand in the rest pose: capturing in {self.countdown_s:g} s"


class ORIENT2_OT_heading_pose(_Reporting, bpy.types.Operator):
    """After a countdown, hold the heading pose (both arms lowered 60° from the stance, the rest still): the
    subject's heading and every strap's yaw follow from it and the stance calibration"""

    bl_idname = "orient2.heading_pose"
    bl_label = "Heading Pose"

    countdown_s: FloatProperty(name="Countdown", default=3.0, min=0.0, unit="TIME_ABSOLUTE")
    window_s: FloatProperty(name="Window", default=1.0, min=0.1, unit="TIME_ABSOLUTE")

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if not (_poll_streaming(cls, context) and _poll_mapped_rig(cls, context)):
            return False
        session = live.current()
        if session.heading_pending:
            return _cannot(cls, "holding the heading pose now")
        if session.calibration is None or session.calibration_state:
            return _cannot(cls, "calibrate in the stance first")
        return True

    def run(self, context: bpy.types.Context) -> str:
        _session().heading_pose(self.countdown_s, self.window_s)
        return f"lower both arms 60° and hold still: capturing in {self.countdown_s:g} s"


def _take_dir(context: bpy.types.Context) -> Path:
    folder = bpy.path.abspath(context.scene.orient2.take_dir) if context.scene.orient2.take_dir else ""
    path = Path(folder) if folder else live.default_take_dir()
    path.mkdir(parents=True, exist_ok=True)
    return path


def _add_take(context: bpy.types.Context, path: Path) -> None:
    takes = context.scene.orient2.takes
    if str(path) not in [t.filepath for t in takes]:
        item = takes.add()
        item.name, item.filepath = path.stem, str(path)
        context.scene.orient2.takes_index = len(takes) - 1


class ORIENT2_OT_record(_Reporting, bpy.types.Operator):
    """Start recording a take journal (raw device data, mapping, calibration), or stop and add it to the takes"""

    bl_idname = "orient2.record"
    bl_label = "Record / Stop"

    planned_s: FloatProperty(name="Planned take", default=600.0, min=0.0, unit="TIME_ABSOLUTE",
                             description="Warn when a device's battery will not last this long")

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        session = live.current()
        if session is not None and session.recording:
            return True
        return _poll_streaming(cls, context)

    def run(self, context: bpy.types.Context) -> str:
        session = live.current()
        if session is not None and session.recording:
            path = session.stop_recording()
            _add_take(context, path)
            return f"recorded {path.name}"
        session = _session()
        short = {d.address: left for d in session.devices
                 if (left := session.net.capture_left_s(d.address, session.statuses.get(d.address))) is not None
                 and left < self.planned_s}
        if short:
            self.report({"WARNING"}, f"battery will not last the planned {self.planned_s / 60:.0f} min take: "
                        + ", ".join(f"device {a} ({left / 60:.0f} min left)" for a, left in sorted(short.items())))
        folder = _take_dir(context)
        n = 1 + len(list(folder.glob(f"take_*{core_take.SUFFIX}")))
        while (folder / f"take_{n:03d}{core_take.SUFFIX}").exists():
            n += 1
        session.start_recording(folder / f"take_{n:03d}{core_take.SUFFIX}")
        return f"recording {session.take_path.name}"


class ORIENT2_OT_bake_take(_Reporting, bpy.types.Operator):
    """Bake the selected take onto the rig: one Action named after the take"""

    bl_idname = "orient2.bake_take"
    bl_label = "Bake Take"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads a plain set)

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        settings = context.scene.orient2
        if not 0 <= settings.takes_index < len(settings.takes):
            return _cannot(cls, "no take selected: record one or import a .o2take")
        if not Path(settings.takes[settings.takes_index].filepath).is_file():
            return _cannot(cls, "the selected take's file is missing")
        return _poll_rig(cls, context)

    push_to_nla: BoolProperty(name="Push to NLA", default=False,
                              description="Put the Action on a new NLA track instead of making it the active one")
    set_scene_rate: BoolProperty(name="Set scene rate", default=True,
                                 description="Set the scene frame rate and range to the take's")

    def run(self, context: bpy.types.Context) -> str:
        settings = context.scene.orient2
        if not 0 <= settings.takes_index < len(settings.takes):
            raise armature.AddonError("no take selected")
        take = settings.takes[settings.takes_index]
        if settings.character is not None and settings.character is not settings.armature:
            act, warnings = character.bake_onto_character(context, take.filepath, take.name)
            for w in warnings:
                self.report({"WARNING"}, w)
            return f"baked {take.name} onto {settings.character.name} as Action {act.name!r}"
        anim = character.read_take_or_clip(take.filepath)[0]
        act = bake_into_rig(context, _rig(context), anim, take.name, push_to_nla=self.push_to_nla,
                            set_scene_rate=self.set_scene_rate)
        return f"baked {anim.n_frames} frames into Action {act.name!r}"


class ORIENT2_OT_auto_map(_Reporting, bpy.types.Operator):
    """Suggest the full-body mapping for the connected devices, any count (ids 1-15 unconnected), from names or shape"""

    bl_idname = "orient2.auto_map"
    bl_label = "Auto-map"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads a plain set)

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_rig(cls, context, object_mode=False)

    def run(self, context: bpy.types.Context) -> str:
        obj = _rig(context)
        skeleton = character.character_skeleton(obj)  # a Rigify rig: its deform tree
        session = live.current()
        ids = list(session.addresses) if session is not None else None
        if session is not None and type(session.net).__name__ == "VmcSource":  # each VMC bone on its joint
            from orient2_core.host.vmc import vmc_mapping

            result = vmc_mapping(skeleton, ids)
        else:
            result = core_mapping.suggest_mapping(skeleton, ids)
        _set_rows(obj, result)
        return result.summary(ids or ())


def _set_rows(obj: bpy.types.Object, result: core_mapping.Mapping) -> None:
    obj.orient2_mapping.clear()
    for device, joint in result.joints.items():
        row = obj.orient2_mapping.add()
        row.device, row.bone = device, joint
    obj.orient2_mapping_index = 0


class ORIENT2_OT_mapping_save(_Reporting, ExportHelper, bpy.types.Operator):
    """Save the rig's mapping as an orient2 mapping file (JSON)"""

    bl_idname = "orient2.mapping_save"
    bl_label = "Save Mapping"

    filename_ext = ".map.json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_mapped_rig(cls, context)

    def run(self, context: bpy.types.Context) -> str:
        core_mapping.save_mapping(live.rig_mapping(_rig(context)), self.filepath)
        return f"wrote {self.filepath}"


class ORIENT2_OT_mapping_load(_Reporting, ImportHelper, bpy.types.Operator):
    """Load an orient2 mapping file onto the rig (checked against its bones)"""

    bl_idname = "orient2.mapping_load"
    bl_label = "Load Mapping"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads a plain set)

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_rig(cls, context, object_mode=False)

    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def run(self, context: bpy.types.Context) -> str:
        obj = _rig(context)
        result = core_mapping.load_mapping(self.filepath, armature.skeleton_from_armature(obj))
        _set_rows(obj, result)
        return f"loaded {len(result.joints)} devices"


CLASSES = (
    ORIENT2_OT_import_bvh,
    ORIENT2_OT_import_take,
    ORIENT2_OT_bake_file,
    ORIENT2_OT_export,
    ORIENT2_OT_refresh_ports,
    ORIENT2_OT_mapping_add,
    ORIENT2_OT_mapping_remove,
    ORIENT2_OT_connect,
    ORIENT2_OT_disconnect,
    ORIENT2_OT_use_rig,
    ORIENT2_OT_calibrate,
    ORIENT2_OT_heading_pose,
    ORIENT2_OT_record,
    ORIENT2_OT_bake_take,
    ORIENT2_OT_auto_map,
    ORIENT2_OT_mapping_save,
    ORIENT2_OT_mapping_load,
)


def menu_import(self, _context: bpy.types.Context) -> None:
    self.layout.operator(ORIENT2_OT_import_take.bl_idname, text=f"Orient-2 Take ({core_take.SUFFIX})")
    self.layout.operator(ORIENT2_OT_import_bvh.bl_idname, text="Orient-2 Rig from BVH (.bvh)")


def menu_export(self, _context: bpy.types.Context) -> None:
    for fmt, label in (("BVH", "BVH (.bvh)"), ("USD", "UsdSkel (.usda)"), ("FBX", "FBX (.fbx)")):
        self.layout.operator(ORIENT2_OT_export.bl_idname, text=f"Orient-2 Animation {label}").format = fmt


MENUS = ((bpy.types.TOPBAR_MT_file_import, menu_import), (bpy.types.TOPBAR_MT_file_export, menu_export))
