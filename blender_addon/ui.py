"""The 3D View sidebar tab "Orient-2": Source, Skeleton, Mapping and Takes panels over the operators; and the file
handlers that make a ``.o2take`` or ``.bvh`` dropped onto the 3D viewport (or the outliner) import as File > Import
would (Blender 4.1+)."""

from __future__ import annotations

import bpy

from . import live

__all__ = ["CLASSES"]


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Orient-2"


class ORIENT2_PT_source(_Panel, bpy.types.Panel):
    bl_label = "Source"
    bl_idname = "ORIENT2_PT_source"

    def draw(self, context: bpy.types.Context) -> None:
        settings = context.scene.orient2
        layout = self.layout
        layout.prop(settings, "source", expand=True)
        if settings.source == "SERIAL":
            row = layout.row(align=True)
            row.prop_search(settings, "port", settings, "ports", text="")
            row.operator("orient2.refresh_ports", text="", icon="FILE_REFRESH")
        elif settings.source == "URL":
            layout.prop(settings, "url")
        else:
            layout.prop(settings, "sim_devices")
            layout.prop(settings, "sim_clip")
        layout.prop(settings, "rate_hz")
        row = layout.row(align=True)
        row.prop(settings, "vmc_out", toggle=True, icon="OUTLINER_DATA_SPEAKER")
        sub = row.row(align=True)
        sub.enabled = settings.vmc_out
        sub.prop(settings, "vmc_host", text="")
        sub.prop(settings, "vmc_port", text="")
        session = live.current()
        row = layout.row(align=True)
        row.operator("orient2.connect", icon="LINKED")
        row.operator("orient2.disconnect", icon="UNLINKED")
        if session is None:
            layout.label(text="Not connected")
            return
        c = session.counters
        box = layout.box()
        box.label(text=f"{session.status}: {c.frames_in} frames, {c.frames_lost} lost, "
                       f"{100 * c.loss_fraction:.1f} % samples lost")
        latency = "-" if c.link_latency_p50_ms is None else f"{c.link_latency_p50_ms:.1f}"
        box.label(text=f"shown {c.frames_applied}, skipped {c.frames_skipped}; latency: link {latency} ms, "
                       f"queue {c.queue_ms:.1f} ms, pose {c.apply_ms:.2f} ms")
        if session.vmc_status:
            box.label(text=session.vmc_status)
        if session.error:
            box.label(text=session.error, icon="ERROR")
        col = layout.column(align=True)
        loss_of = c.loss_per_device(session.addresses)
        for d in session.devices:
            st = session.statuses.get(d.address)
            battery = f"{st.battery_mv / 1000:.2f} V" if st else "?"
            if st is not None and st.charge is not None:
                battery += f" {st.charge:.0%}"
            left = session.net.capture_left_s(d.address, st)
            if left is not None:
                battery += f", {left / 60:.0f} min left"
            loss = 100 * loss_of[d.address]
            col.label(text=f"#{d.address}  serial {d.serial}  battery {battery}  loss {loss:.1f} %",
                      icon="ERROR" if left is not None and left < 600 else "NONE")


class ORIENT2_PT_skeleton(_Panel, bpy.types.Panel):
    bl_label = "Skeleton"
    bl_idname = "ORIENT2_PT_skeleton"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        layout.prop(context.scene.orient2, "armature")
        layout.operator("orient2.import_bvh", icon="ARMATURE_DATA")


class ORIENT2_UL_mapping(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0) -> None:
        row = layout.row(align=True)
        row.prop(item, "device", text="", emboss=False)
        row.prop_search(item, "bone", data.pose, "bones", text="")


class ORIENT2_PT_mapping(_Panel, bpy.types.Panel):
    bl_label = "Mapping"
    bl_idname = "ORIENT2_PT_mapping"

    def draw(self, context: bpy.types.Context) -> None:
        obj = context.scene.orient2.armature
        layout = self.layout
        if obj is None:
            layout.label(text="Pick a rig in the Skeleton panel")
            return
        row = layout.row()
        row.template_list("ORIENT2_UL_mapping", "", obj, "orient2_mapping", obj, "orient2_mapping_index", rows=4)
        col = row.column(align=True)
        col.operator("orient2.mapping_add", text="", icon="ADD")
        col.operator("orient2.mapping_remove", text="", icon="REMOVE")
        i = obj.orient2_mapping_index
        if 0 <= i < len(obj.orient2_mapping):
            layout.prop(obj.orient2_mapping[i], "offset")
        layout.operator("orient2.auto_map", icon="AUTO")
        row = layout.row(align=True)
        row.operator("orient2.mapping_load", icon="FILE_FOLDER")
        row.operator("orient2.mapping_save", icon="FILE_TICK")


class ORIENT2_PT_capture(_Panel, bpy.types.Panel):
    bl_label = "Calibrate & Record"
    bl_idname = "ORIENT2_PT_capture"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        session = live.current()
        layout.operator("orient2.use_rig", icon="ARMATURE_DATA")
        layout.operator("orient2.calibrate", icon="POSE_HLT")
        layout.operator("orient2.heading_pose", icon="ORIENTATION_VIEW")
        if session is not None and session.calibration_state:
            layout.label(text=session.calibration_state, icon="TIME")
        elif session is not None and session.calibration is not None:
            spread = max(session.calibration.spread_deg, default=0.0)
            layout.label(text=f"calibrated ({len(session.calibration.device_ids)} devices, spread ≤ {spread:.1f}°)")
            if session.heading_result:
                layout.label(text=session.heading_result)
        recording = session is not None and session.recording
        layout.operator("orient2.record", text="Stop" if recording else "Record",
                        icon="SNAP_FACE" if recording else "REC", depress=recording)
        if recording:
            layout.label(text=f"recording {session.take_path.name}")
        layout.prop(context.scene.orient2, "take_dir")


class ORIENT2_UL_takes(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0) -> None:
        layout.label(text=item.name, icon="FILE")


class ORIENT2_PT_takes(_Panel, bpy.types.Panel):
    bl_label = "Takes"
    bl_idname = "ORIENT2_PT_takes"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        settings = context.scene.orient2
        layout.template_list("ORIENT2_UL_takes", "", settings, "takes", settings, "takes_index", rows=3)
        layout.operator("orient2.bake_take", icon="NLA_PUSHDOWN")
        layout.operator("orient2.bake_file", icon="ACTION")
        row = layout.row(align=True)
        for fmt in ("BVH", "USD", "FBX"):
            row.operator("orient2.export", text=fmt).format = fmt


def _file_handlers() -> tuple[type, ...]:
    if not hasattr(bpy.types, "FileHandler"):  # Blender < 4.1
        return ()
    from bpy_extras.io_utils import poll_file_object_drop

    from orient2_core.body.take import SUFFIX

    class ORIENT2_FH_take(bpy.types.FileHandler):
        bl_idname = "ORIENT2_FH_take"
        bl_label = "Orient-2 take"
        bl_import_operator = "orient2.import_take"
        bl_file_extensions = SUFFIX

        @classmethod
        def poll_drop(cls, context: bpy.types.Context) -> bool:
            return poll_file_object_drop(context)

    class ORIENT2_FH_bvh(bpy.types.FileHandler):
        bl_idname = "ORIENT2_FH_bvh"
        bl_label = "Orient-2 rig from BVH"
        bl_import_operator = "orient2.import_bvh"
        bl_file_extensions = ".bvh"

        @classmethod
        def poll_drop(cls, context: bpy.types.Context) -> bool:
            return poll_file_object_drop(context)

    return ORIENT2_FH_take, ORIENT2_FH_bvh


CLASSES = (*_file_handlers(), ORIENT2_PT_source, ORIENT2_PT_skeleton, ORIENT2_UL_mapping, ORIENT2_PT_mapping,
           ORIENT2_PT_capture, ORIENT2_UL_takes, ORIENT2_PT_takes)
