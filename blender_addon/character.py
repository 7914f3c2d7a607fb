"""The Character: an artist's own rig driven through the core retarget (:mod:`orient2_core.body.retarget`), live
and when baking, distinct from the actor skeleton the devices are mapped to.

**Reading the rig.** The character's core skeleton is read in *armature space* (:func:`character_skeleton`):
Blender Z-up → the core's Y-up, in armature units, every bone (each pose bone's channels are relative to its
own rest orientation ``matrix_local``, so rolls are the conversions' business, not the retarget's). The retarget
turns the actor's body frame into the character's, so a rig whose data lies in centimetres with Y up (Blender's
FBX importer: object rotated X +90°, scale 0.01) or is parented, rotated and scaled as a whole is driven in its own
axes; the armature object's transform (and its parents') then places it in the scene, as the artist set it. Nothing
here changes the rig's rest data, constraints or object transform.

**Rigify generated rigs** (a ``DEF-spine`` and an ``ORG-spine`` bone): the deform bones are driven by constraints,
so posing them does nothing. The skeleton read is the ``DEF-`` tree (each deform bone parented to the deform bone
of its ``ORG-`` parent), which auto-maps like any humanoid; the pose is written through the FK controls
(``torso``, ``spine_fk*``, ``neck``, ``head``, ``shoulder.*``, ``upper_arm_fk.*`` ... ``toe_fk.*``), with the arm
and leg switches (``IK_FK`` on ``upper_arm_parent.*`` / ``thigh_parent.*``) set to FK. Each control takes the
rotation change that brings its deform bone to the retargeted pose, level by level of the control hierarchy, with
a depsgraph update in between when baking; live, the level-by-level turns are predicted without one
(:class:`RigifyWriter`). IK controls are left alone (docs/retarget.md says how to
bake to IK afterwards).
"""

from __future__ import annotations

import itertools

import bpy
import numpy as np
from numpy.typing import NDArray

from orient2_core.body.presets import PRESETS
from orient2_core.body.retarget import BoneMap, Retarget
from orient2_core.model import frames, quat
from orient2_core.model.skeleton import Animation, Skeleton

from . import action, pose_math
from .armature import AddonError, rig_rest, rig_scale, skeleton_from_armature

__all__ = ["CLASSES", "Character", "RigifyActorWriter", "RigifyWriter", "attach", "bake_onto_character", "bone_map_of",
           "character_skeleton", "is_rigify"]

#: Rigify deform bone → the FK control that moves it ({S}: the side).
RIGIFY_CONTROLS: tuple[tuple[str, str], ...] = (
    ("DEF-spine", "torso"), ("DEF-spine", "spine_fk"),
    ("DEF-spine.001", "spine_fk.001"), ("DEF-spine.002", "spine_fk.002"), ("DEF-spine.003", "spine_fk.003"),
    ("DEF-spine.004", "neck"), ("DEF-spine.006", "head"),
    ("DEF-shoulder.{S}", "shoulder.{S}"), ("DEF-upper_arm.{S}.001", "upper_arm_fk.{S}"),
    ("DEF-forearm.{S}.001", "forearm_fk.{S}"), ("DEF-hand.{S}", "hand_fk.{S}"),
    ("DEF-thigh.{S}.001", "thigh_fk.{S}"), ("DEF-shin.{S}.001", "shin_fk.{S}"), ("DEF-foot.{S}", "foot_fk.{S}"),
    ("DEF-toe.{S}", "toe_fk.{S}"),
)  # fmt: skip
# (a split limb's second deform bone carries its whole twist: Rigify's first one takes only part of it)
_RIGIFY_SWITCHES = ("upper_arm_parent.{S}", "thigh_parent.{S}")
_SOLVER_PASSES = 3
TAKE_WRITE_WAIT_S = 10.0  # how long reading a take just stopped waits for its journal to finish on disk


def is_rigify(obj: bpy.types.Object) -> bool:
    """Whether ``obj`` is a Rigify *generated* rig (deform bones driven by ORG/MCH bones and controls)."""
    bones = obj.data.bones
    return "DEF-spine" in bones and "ORG-spine" in bones


def _deform_tree(obj: bpy.types.Object) -> tuple[list[str], list[int]]:
    """Rigify's deform bones, parents first, each parented to the deform bone of its nearest ORG/DEF ancestor."""
    bones = obj.data.bones
    deform = [b for b in bones if b.name.startswith("DEF-")]
    parent_of: dict[str, str | None] = {}
    for b in deform:
        p, found = b.parent, None
        while p is not None and found is None:
            if p.name.startswith("DEF-"):
                found = p.name
            elif p.name.startswith("ORG-") and "DEF-" + p.name[4:] in bones and "DEF-" + p.name[4:] != b.name:
                found = "DEF-" + p.name[4:]
            p = p.parent
        parent_of[b.name] = found
    order: list[str] = []
    placed: set[str] = set()

    def place(name: str, trail: tuple[str, ...] = ()) -> None:
        if name in placed or name in trail:
            return
        parent = parent_of[name]
        if parent is not None:
            place(parent, (*trail, name))
        if name not in placed:
            placed.add(name)
            order.append(name)

    for b in deform:
        place(b.name)
    index = {n: i for i, n in enumerate(order)}
    parents = [index.get(parent_of[n], -1) if parent_of[n] is not None else -1 for n in order]
    parents = [p if p < i else -1 for i, p in enumerate(parents)]
    return order, parents


def character_skeleton(obj: bpy.types.Object, *, world: bool = False) -> Skeleton:
    """The character's core skeleton: every bone, or for a Rigify generated rig its deform tree. In armature space
    (Y-up, armature units / ``orient2_scale``: what posing the rig needs), or with ``world`` in the scene (the
    armature object's transform and its parents' applied, scene units: what a BVH/USD of the character needs)."""
    if obj is None or obj.type != "ARMATURE":
        raise AddonError("pick an armature object as the character")
    if not is_rigify(obj) and not world:
        return skeleton_from_armature(obj)
    if is_rigify(obj):
        names, parents = _deform_tree(obj)
    else:
        base = skeleton_from_armature(obj)
        names, parents = list(base.names), base.parents.tolist()
    bones = obj.data.bones
    heads = np.array([bones[n].head_local for n in names], np.float64)
    tails = np.array([bones[n].tail_local for n in names], np.float64)
    scale = rig_scale(obj)
    if world:
        m = np.array(obj.matrix_world, np.float64)
        heads, tails = heads @ m[:3, :3].T + m[:3, 3], tails @ m[:3, :3].T + m[:3, 3]
        scale = 1.0
    return pose_math.skeleton_from_rest(names, parents, heads, tails, scale)


class DirectWriter:
    """Writes character local rotations (and the pelvis translation) straight to the matching pose bones."""

    def __init__(self, obj: bpy.types.Object, skeleton: Skeleton, translated: list[int]) -> None:
        rest = rig_rest(obj, skeleton.names)
        self.obj, self.skeleton = obj, skeleton
        self.joints = np.flatnonzero(rest.present)
        self.convert = pose_math.PoseConverter(rest.rotations[self.joints], rest.axes)  # the rig's world axes
        self.rest = rest
        self.scale = rig_scale(obj)
        bones = obj.pose.bones
        self.bones = np.array([bones.find(skeleton.names[j]) for j in self.joints])
        for j in self.joints:
            bones[skeleton.names[j]].rotation_mode = "QUATERNION"
        self.translated = [j for j in translated if rest.present[j]]
        self.buffer = np.empty(len(bones) * 4, np.float32)
        bones.foreach_get("rotation_quaternion", self.buffer)
        self._rows = self.buffer.reshape(-1, 4)

    def write(self, local: NDArray[np.float64], translation: NDArray[np.float64]) -> None:
        self._rows[self.bones] = self.convert.frame(local[self.joints])
        bones = self.obj.pose.bones
        bones.foreach_set("rotation_quaternion", self.buffer)
        rest_inv = quat.conjugate(self.rest.rotations)
        for j in self.translated:
            bones[self.skeleton.names[j]].location = pose_math.root_location(
                translation[j], rest_inv[j], self.rest.offsets[j], self.scale, self.rest.axes)
        self.obj.update_tag()


class RigifyWriter:
    """Poses a Rigify generated rig's FK controls so its deform bones take the retargeted pose (module docstring).

    Armature-space rotations: the deform bone ``d`` should have ``P_d = Z ⊗ W_d ⊗ Z* ⊗ B_d`` (``W_d`` the core
    world rotation, ``B_d`` its rest); each control is turned by ``P_d ⊗ (current P_d)*`` about its head, parents'
    levels first, and ``torso`` is placed at the pelvis.

    Two ways to know "current P_d" below a control just turned. **Settled** (baking: ``settle = True``): a
    depsgraph update after each level, exact through all of Rigify's constraints, ``passes`` times — a few
    hundred ms a frame on a 700-bone rig. **Predicted** (live, the default): no depsgraph update at all; the pose
    Blender last evaluated (on the previous redraw) is read once, and each control's turn is carried down to the
    deform bones below it as the rigid motion it is (a deform bone moves with the controls of its deform-tree
    ancestors), each control's local channels computed against its parent's predicted pose. What the prediction
    misses (Rigify's non-rigid links: spine pivots, stretch-to tweaks) the next frame corrects, as it starts from
    the evaluated result; Blender evaluates the rig once per redraw, as for any pose change."""

    def __init__(self, obj: bpy.types.Object, skeleton: Skeleton) -> None:
        self.obj, self.skeleton = obj, skeleton
        pose = obj.pose.bones
        pairs = []
        for deform, control in RIGIFY_CONTROLS:
            for side in ("L", "R") if "{S}" in deform else ("",):
                d, c = deform.replace("{S}", side), control.replace("{S}", side)
                if d in skeleton.names and c in pose:
                    pairs.append((skeleton.index(d), d, c))
        if not pairs:
            raise AddonError(f"{obj.name!r} looks like a Rigify rig but has none of its FK controls")
        depth = {c: _depth(pose[c]) for _, _, c in pairs}
        levels: dict[int, list[tuple[int, str, str]]] = {}
        for p in pairs:
            levels.setdefault(depth[p[2]], []).append(p)
        self.levels = [levels[k] for k in sorted(levels)]
        bones = obj.data.bones
        self.rest = {d: quat.from_matrix(np.array(bones[d].matrix_local, np.float64)[:3, :3]) for _, d, _ in pairs}
        self.scale = rig_scale(obj)
        for side in ("L", "R"):
            for name in _RIGIFY_SWITCHES:
                pb = pose.get(name.replace("{S}", side))
                if pb is not None and "IK_FK" in pb:
                    pb["IK_FK"] = 1.0  # FK
        for _, _, c in pairs:
            pb = pose[c]
            if pb.rotation_mode != "QUATERNION":
                pb.rotation_mode = "QUATERNION"
        self.controls = [c for _, _, c in pairs]
        #: Solver passes per pose when settled: baking uses :data:`_SOLVER_PASSES`.
        self.passes = 1
        self.settle = False
        # the deform tree's controlled ancestor of each controlled deform bone (whose turn it rides on)
        controlled = {j for j, _, _ in pairs}
        self._rides_on: dict[str, str | None] = {}
        for j, d, _ in pairs:
            a = int(skeleton.parents[j])
            while a >= 0 and a not in controlled:
                a = int(skeleton.parents[a])
            self._rides_on[d] = skeleton.names[a] if a >= 0 else None
        self._rest_c = {c: np.array(bones[c].matrix_local, np.float64) for _, _, c in pairs}
        self._rest_d = {d: np.array(bones[d].matrix_local, np.float64) for _, d, _ in pairs}
        #: the torso control's rest relative to the pelvis deform bone's (kept when it is placed at the pelvis)
        self._torso = {c: self._rest_c[c] @ np.linalg.inv(self._rest_d[d]) for _, d, c in pairs if c == "torso"}
        self._torso_m = _matrix(self._torso["torso"]) if self._torso else None
        # forward kinematics by depth, one vectorised step per level, over the controlled deform bones' ancestors
        # only (not Rigify's face and fingers); positions along the torso's chain only (what places it)
        parents = skeleton.parents

        def chain(j: int) -> list[int]:
            out = []
            while j >= 0:
                out.append(j)
                j = int(parents[j])
            return out

        needed = sorted({a for j in controlled for a in chain(j)})
        depth_of = {j: len(chain(j)) - 1 for j in needed}
        self._fk_levels = [(np.array([j for j in needed if depth_of[j] == k]),
                            np.array([parents[j] for j in needed if depth_of[j] == k]))
                           for k in range(1, max(depth_of.values()) + 1)]
        self._roots = np.array([j for j in needed if depth_of[j] == 0])
        self._torso_chain = [chain(j)[::-1] for j, _, c in pairs if c == "torso"]

    def _targets(self, local: NDArray[np.float64], translation: NDArray[np.float64]
                 ) -> tuple[dict[str, NDArray[np.float64]], dict[str, NDArray[np.float64]]]:
        world = np.empty_like(local)
        world[self._roots] = local[self._roots]
        for idx, par in self._fk_levels:
            world[idx] = quat.multiply(world[par], local[idx])
        joints = [j for level in self.levels for j, _, _ in level]
        names = [d for level in self.levels for _, d, _ in level]
        zup = frames.ZUP_FROM_YUP
        rest = np.array([self.rest[d] for d in names])
        want = quat.multiply(quat.multiply(quat.multiply(zup, world[joints]), quat.conjugate(zup)), rest)
        want_pos = {}
        for torso_chain in self._torso_chain:
            pos = translation[torso_chain[0]]
            for a, b in itertools.pairwise(torso_chain):
                pos = pos + quat.rotate(world[a], translation[b])
            want_pos[self.skeleton.names[torso_chain[-1]]] = frames.convert_vectors(zup, pos) * self.scale
        return dict(zip(names, want, strict=True)), want_pos

    def _control_matrix(self, c: str, d: str, have_d: NDArray[np.float64], m: NDArray[np.float64],
                        want: NDArray[np.float64], want_pos: NDArray[np.float64] | None) -> NDArray[np.float64]:
        """The control's new armature-space matrix, from its deform bone's pose ``have_d`` and its own ``m``."""
        if c == "torso":  # the master control: placed absolutely (its rest offset to the pelvis kept)
            target = np.eye(4)
            target[:3, :3] = quat.to_matrix(want)
            target[:3, 3] = want_pos
            return target @ self._torso[c]
        err = quat.multiply(want, quat.conjugate(quat.from_matrix(have_d[:3, :3])))
        out = m.copy()
        out[:3, :3] = quat.to_matrix(quat.multiply(err, quat.from_matrix(m[:3, :3])))
        return out

    def write(self, local: NDArray[np.float64], translation: NDArray[np.float64]) -> None:
        want, want_pos = self._targets(local, translation)
        if self.settle:
            self._write_settled(want, want_pos)
        else:
            self._write_predicted(want, want_pos)

    def _write_settled(self, want: dict, want_pos: dict) -> None:
        pose = self.obj.pose.bones
        layer = bpy.context.view_layer
        for _ in range(self.passes):
            for level in self.levels:
                for _, d, c in level:
                    m = self._control_matrix(c, d, np.array(pose[d].matrix, np.float64),
                                             np.array(pose[c].matrix, np.float64), want[d], want_pos.get(d))
                    pose[c].matrix = _matrix(m)
                layer.update()

    def _write_predicted(self, want: dict, want_pos: dict) -> None:
        from mathutils import Matrix, Vector  # mathutils' 4x4 products: a few hundred ns each, numpy's a few µs

        pose = self.obj.pose.bones
        moved: dict[str, Matrix] = {}  # deform bone -> the rigid motion its subtree took this frame
        eye = Matrix.Identity(4)
        names = list(want)
        rotation = dict(zip(names, quat.to_matrix(np.array([want[d] for d in names])).tolist(), strict=True))
        for level in self.levels:
            for _, d, c in level:
                # the motion d's subtree took already: its own (a second control on it: torso, then spine_fk)
                # or its controlled ancestor's
                ride = moved.get(d) or moved.get(self._rides_on[d]) or eye
                pb = pose[c]
                m = ride @ pb.matrix
                w = Matrix(rotation[d])
                if c == "torso":  # the master control: placed absolutely (its rest offset to the pelvis kept)
                    new = Matrix.LocRotScale(Vector(want_pos[d].tolist()), w, None) @ self._torso_m
                else:
                    have = (ride @ pose[d].matrix).to_3x3().normalized()  # (Rigify's stretch-to scales it)
                    rot = w @ have.transposed() @ m.to_3x3()
                    new = rot.to_4x4()
                    new.translation = m.translation
                moved[d] = new @ m.inverted_safe() @ ride
                parent = pb.parent
                if parent is None:
                    pb.matrix_basis = pb.bone.matrix_local.inverted_safe() @ new
                else:
                    pb.matrix_basis = pb.bone.convert_local_to_pose(
                        new, pb.bone.matrix_local, parent_matrix=ride @ parent.matrix,
                        parent_matrix_local=parent.bone.matrix_local, invert=True)
        self.obj.update_tag()

    def key(self, frame: float) -> None:
        pose = self.obj.pose.bones
        for c in self.controls:
            pose[c].keyframe_insert("rotation_quaternion", frame=frame, group=c)
            if c == "torso":
                pose[c].keyframe_insert("location", frame=frame, group=c)


def _matrix(m: NDArray[np.float64]):
    from mathutils import Matrix

    return Matrix(m.tolist())


def _depth(pb: bpy.types.PoseBone) -> int:
    d = 0
    while pb.parent is not None:
        pb = pb.parent
        d += 1
    return d


class Character:
    """An actor skeleton's motion on a character rig: the core :class:`Retarget` plus the rig's writer.

    ``warnings``: the retarget's doubts (mapping, rest alignment), plus what to know about the rig (Rigify: FK)."""

    def __init__(self, obj: bpy.types.Object, actor: Skeleton, bone_map: BoneMap | None = None, *,
                 source_stance: NDArray[np.float64] | None = None, allow_partial: bool = False) -> None:
        self.obj = obj
        self.skeleton = character_skeleton(obj)
        self.retarget = Retarget(actor, self.skeleton, bone_map, source_stance=source_stance,
                                 allow_partial=allow_partial)
        self.warnings = list(self.retarget.warnings)
        self.rigify = is_rigify(obj)
        pelvis = self.retarget.target_roles["pelvis"]
        if self.rigify:
            self.writer: DirectWriter | RigifyWriter = RigifyWriter(obj, self.skeleton)
            self.warnings.append("Rigify rig: driven through its FK controls (arms and legs switched to FK)")
        else:
            self.writer = DirectWriter(obj, self.skeleton, [pelvis])

    def pose_frame(self, actor_local: NDArray[np.float64], actor_translation: NDArray[np.float64] | None = None
                   ) -> None:
        """Pose the character from one frame of the actor's local rotations (J_actor, 4) (and translations)."""
        local, trans = self.retarget.pose(actor_local[None], None if actor_translation is None
                                          else actor_translation[None])
        self.writer.write(local[0], trans[0])

    def bake(self, anim: Animation, name: str, *, frame_start: float = 1.0, frame_step: float = 1.0,
             push_to_nla: bool = False) -> bpy.types.Action:
        """The actor animation ``anim`` baked onto the character as one Action ``name``."""
        out = self.retarget.animation(anim)
        if not self.rigify:
            return action.bake_animation(self.obj, out, name, frame_start=frame_start, frame_step=frame_step,
                                         push_to_nla=push_to_nla)
        adt = self.obj.animation_data or self.obj.animation_data_create()
        adt.action = bpy.data.actions.new(name)
        self.writer.passes, self.writer.settle = _SOLVER_PASSES, True
        try:
            for i in range(out.n_frames):
                self.writer.write(out.rotations[i], out.translations[i])
                self.writer.key(frame_start + i * frame_step)
        finally:
            self.writer.passes, self.writer.settle = 1, False
        return adt.action


# --- the add-on's Character: settings, live hook, bake, panel ---------------------------------------------------


def bone_map_of(settings) -> BoneMap | None:
    """The scene's bone map for the character: a preset name or a bone-map file, with the declared rest."""
    text = settings.character_bone_map.strip()
    rest = settings.character_rest.strip() or "auto"
    if not text:
        return None if rest == "auto" else BoneMap(rest=rest)
    bm = BoneMap.parse(text if text.lower() in PRESETS else bpy.path.abspath(text))
    return BoneMap(bm.bones, bm.preset, bm.rest if rest == "auto" else rest)


class _AlsoCharacter:
    """Stands in for a live session's rig writer: poses the actor rig as before, then the character from the same
    joint-local rotations (the actor's stance translations)."""

    def __init__(self, actor_writer, ch: Character) -> None:
        self.actor_writer, self.character = actor_writer, ch

    def write(self, q_local: NDArray[np.float64]) -> None:
        self.actor_writer.write(q_local)
        self.character.pose_frame(q_local)


class RigifyActorWriter:
    """A Rigify rig the devices are mapped to directly (on its ``DEF-`` bones): the session's full-armature local
    rotations → the deform tree's → :class:`RigifyWriter` (its deform bones cannot be posed themselves)."""

    def __init__(self, obj: bpy.types.Object, full: Skeleton) -> None:
        self.full = full
        self.tree = character_skeleton(obj)
        self.index = np.array([full.index(n) for n in self.tree.names])
        self.writer = RigifyWriter(obj, self.tree)

    def write(self, q_local: NDArray[np.float64]) -> None:
        world = np.empty_like(q_local)
        for j, p in enumerate(self.full.parents):
            world[j] = q_local[j] if p < 0 else quat.multiply(world[p], q_local[j])
        w = world[self.index]
        parents = self.tree.parents
        local = w.copy()
        kids = np.flatnonzero(parents >= 0)
        local[kids] = quat.multiply(quat.conjugate(w[parents[kids]]), w[kids])
        self.writer.write(local, self.tree.offsets)


def attach(session, settings) -> list[str]:
    """After ``session.set_rig``: drive the scene's Character too (retargeted from the session's skeleton), or a
    Rigify actor rig through its FK controls. Returns warnings for the user (empty when all is plain)."""
    if session.writer is None or session.rig is None:
        return []
    target = settings.character
    if target is not None and target is not session.rig:
        stance = session.capture.stance  # the pose the actor is calibrated in (None: the rig's rest)
        ch = Character(target, session.skeleton, bone_map_of(settings), source_stance=None if stance is None
                       else stance[0])
        session.writer = _AlsoCharacter(session.writer, ch)
        return ch.warnings
    if is_rigify(session.rig):
        session.writer = RigifyActorWriter(session.rig, session.skeleton)
        return ["Rigify rig: driven through its FK controls (arms and legs switched to FK)"]
    return []


def read_take_or_clip(path: str) -> tuple[Animation, NDArray[np.float64] | None]:
    """A take baked by the core on its actor skeleton (calibration, posing, resampling) with its calibration stance,
    or a BVH/USD clip as it is (its rest the stance). A take just stopped is read once its journal has written
    everything it was handed."""
    from pathlib import Path

    from orient2_core.body import take as core_take
    from orient2_core.formats import exporters

    if Path(path).suffix.lower() == core_take.SUFFIX:
        from orient2_core.body.bake import bake
        from orient2_core.host.capture import wait_written

        if not wait_written(path, TAKE_WRITE_WAIT_S):
            raise AddonError(f"{Path(path).name} is still being written to disk after {TAKE_WRITE_WAIT_S:g} s "
                             "(a slow or full disk?): try again in a moment")
        result = bake(core_take.read_take(path))
        return result.animation, result.calibrations[0].stance_rotations
    return exporters.read_animation(path), None


def bake_onto_character(context: bpy.types.Context, path: str, name: str) -> tuple[bpy.types.Action, list[str]]:
    """Bake Take onto the scene's Character: one Action ``name`` at the take's rate over the scene range."""
    from . import operators

    settings = context.scene.orient2
    anim, stance = read_take_or_clip(path)
    ch = Character(settings.character, anim.skeleton, bone_map_of(settings), source_stance=stance)
    scene = context.scene
    operators._set_scene_rate(scene, anim.rate_hz)
    act = ch.bake(anim, name, frame_start=scene.frame_start)
    scene.frame_end = scene.frame_start + anim.n_frames - 1
    return act, ch.warnings


class ORIENT2_OT_character_check(bpy.types.Operator):
    """Map the actor skeleton (the Rig) onto the Character and say how: roles, rest alignment, doubts"""

    bl_idname = "orient2.character_check"
    bl_label = "Check Character"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        s = context.scene.orient2
        return s.character is not None and s.armature is not None

    def execute(self, context: bpy.types.Context) -> set[str]:
        from orient2_core.errors import Orient2Error

        settings = context.scene.orient2
        try:
            ch = Character(settings.character, skeleton_from_armature(settings.armature), bone_map_of(settings))
        except (Orient2Error, OSError, ValueError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        for w in ch.warnings:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, ch.retarget.describe())
        return {"FINISHED"}


class ORIENT2_OT_character_bone_map_save(bpy.types.Operator):
    """Save the Character's bones by role (as found now, names checked) as a bone-map file to edit and reuse"""

    bl_idname = "orient2.character_bone_map_save"
    bl_label = "Save Bone Map"

    filepath: bpy.props.StringProperty(subtype="FILE_PATH")
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return context.scene.orient2.character is not None

    def invoke(self, context: bpy.types.Context, _event) -> set[str]:
        if not self.filepath:
            self.filepath = f"{context.scene.orient2.character.name}.bonemap.json"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        from orient2_core.body.retarget import find_roles, save_bone_map
        from orient2_core.errors import Orient2Error

        settings = context.scene.orient2
        try:
            sk = character_skeleton(settings.character)
            current = bone_map_of(settings)
            roles = find_roles(sk, current, allow_partial=True)
            rest = current.rest if current is not None else "auto"
            save_bone_map(BoneMap({r: sk.names[j] for r, j in roles.items()}, rest=rest),
                          bpy.path.abspath(self.filepath))
        except (Orient2Error, OSError, ValueError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"wrote {len(roles)} roles to {self.filepath}")
        return {"FINISHED"}


class ORIENT2_PT_character(bpy.types.Panel):
    bl_label = "Character"
    bl_idname = "ORIENT2_PT_character"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Orient-2"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        settings = context.scene.orient2
        layout.prop(settings, "character")
        layout.prop(settings, "character_bone_map")
        layout.prop(settings, "character_rest")
        row = layout.row()
        row.operator("orient2.character_check", icon="ARMATURE_DATA")
        row.operator("orient2.character_bone_map_save", icon="FILE_TICK")


CLASSES = (ORIENT2_OT_character_check, ORIENT2_OT_character_bone_map_save, ORIENT2_PT_character)
