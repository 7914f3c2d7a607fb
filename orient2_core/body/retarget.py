"""Retargeting: motion of the take's actor skeleton → an artist's character skeleton (other names, proportions,
bone counts, rest pose, units and axes), with bone maps from presets or JSON files.

**Roles.** Both skeletons are read as humanoids: the roles of :data:`~orient2_core.body.presets.HUMANOID_ROLES`
(the 15 device-layout roles plus neck, clavicles and toes). A :class:`BoneMap` names the character's bone per role;
without one, roles come from the naming presets of :mod:`~orient2_core.body.presets` (the preset matching most
roles), else from :func:`~orient2_core.body.mapping.suggest_layout` (names, then topology). The chest is the spine
joint where the arms meet; neck, clavicles and toes, where not named, are found from the structure (the joint
after the chest toward the head or each upper arm; the foot's main child). A required role the character lacks is
a :class:`MappingError` unless ``allow_partial`` (its bones then follow their parents).

**What is matched: limb directions.** Key roles present in both skeletons split each into chains (pelvis→chest,
chest→neck→head, chest→clavicle→upper arm→forearm→hand, pelvis→thigh→shin→foot→toe). Bones strictly inside a
chain (extra spine or neck bones, split limb bones) are placed by arc-length fraction along it, so five spine bones
follow three. With the actor's reference pose (its rest, the stance the devices were calibrated in) ``S`` and the
character's *aligned* reference pose ``T`` (below), every carried bone gets the actor's world rotation change::

    W_char(f) = G ⊗ D(f) ⊗ G* ⊗ T_world       D(f) = W_actor(f) ⊗ S_world*

(``D`` slerped between the actor's bones along a chain at the bone's fraction, then turned so the bone points along
the actor's chord over the same stretch of the chain), where ``G`` turns the actor's body
frame into the character's (up: pelvis→chest, left: right→left hip joint), so the character keeps its
own facing and axes. Each bone then points where the actor's bone points, relative to the body, whatever the two
rigs' rests, rolls or units; other bones (fingers, twist leaves, bones above the pelvis) keep their reference
local rotation and follow their parents.

**Rest alignment** (``rest``): what must agree between ``S`` and ``T`` is where each limb points.

- ``"auto"`` (default): ``T`` is the character's rest with every carried bone swung (shortest arc; the chest also
  turned about its axis so the shoulders line up; the pelvis turned until the aligned body frame is the actor's)
  onto the actor's direction: an A-pose rest,
  bent knees or a leaning neck are detected and aligned. :attr:`Retarget.rest_offsets_deg` says how far each key
  bone was from the actor's stance.
- ``"rest"`` / ``"T"``: declared: the character's rest arms *are* the actor's stance (not aligned; the trunk
  and legs are aligned as in auto).
- ``"A:<degrees>"``: declared: an A-pose rest with the upper arms that far below horizontal, raised by that much
  (for an actor calibrated in a T-pose); the trunk and legs as in auto.
- a ``(J, 4)`` array: a chosen pose of the character (local rotations, e.g. a frame of its own Action).

A declared stance is checked against the actor's: a key bone more than :data:`DOUBT_DEG` off gives a warning
(:attr:`Retarget.warnings`), as do left/right looking swapped and a rest very far from the actor's stance.

**Root translation**: the pelvis moves as the actor's pelvis does, scaled by the leg-length ratio (character hip
to ankle over the actor's; this also converts units) and turned by ``G``.

Bone maps are JSON (``docs/retarget.md``), written with :func:`orient2_core.files.write_atomic`.
"""

from __future__ import annotations

import difflib
import itertools
import json
import os
from collections.abc import Mapping as AbcMapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from orient2_core.body import presets
from orient2_core.body.mapping import check_header, suggest_layout
from orient2_core.body.presets import HUMANOID_ROLES, OPTIONAL_ROLES, REQUIRED_ROLES
from orient2_core.errors import MappingError
from orient2_core.files import write_atomic
from orient2_core.model import quat
from orient2_core.model.skeleton import Animation, Skeleton

__all__ = ["DOUBT_DEG", "FORMAT", "LIMB_SEGMENTS", "BoneMap", "Retarget", "direction_errors_deg", "find_roles",
           "limb_directions", "load_bone_map", "read_character", "retarget_animation", "save_bone_map"]

FORMAT = "orient2-bone-map"
VERSION = 1
#: A declared rest whose key bone points more than this far from the actor's stance is reported as doubtful.
DOUBT_DEG = 15.0
Array = NDArray[np.float64]


# --- bone maps -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoneMap:
    """The character's bone for each humanoid role (``bones``), or a naming ``preset`` (``bones`` override it),
    and the character's declared ``rest`` (``"auto"``, ``"rest"``, ``"T"``, ``"A:<deg>"``)."""

    bones: dict[str, str] = field(default_factory=dict)
    preset: str | None = None
    rest: str = "auto"

    def __post_init__(self) -> None:
        bad = sorted(set(self.bones) - set(HUMANOID_ROLES))
        if bad:
            raise MappingError(f"unknown role(s) {', '.join(bad)} in the bone map; roles: {', '.join(HUMANOID_ROLES)}")
        if self.preset is not None and self.preset not in presets.PRESETS:
            raise MappingError(f"unknown bone-map preset {self.preset!r}; presets: {', '.join(presets.PRESETS)}")
        _parse_rest(self.rest)
        twice = sorted({b for b in self.bones.values() if list(self.bones.values()).count(b) > 1})
        if twice:
            raise MappingError(f"bone(s) {', '.join(twice)} serve two roles in the bone map")

    @classmethod
    def parse(cls, text: str) -> BoneMap:
        """A preset name, else a bone-map JSON file's path (what ``--bone-map`` takes)."""
        key = text.strip().lower()
        if key in presets.PRESETS:
            return cls(preset=key)
        if not Path(text).exists():
            raise MappingError(f"--bone-map {text!r} is neither a preset ({', '.join(presets.PRESETS)}) nor a file")
        return load_bone_map(text)

    def to_dict(self) -> dict:
        out: dict = {"format": FORMAT, "version": VERSION}
        if self.preset:
            out["preset"] = self.preset
        out["rest"] = self.rest
        out["bones"] = {r: self.bones[r] for r in HUMANOID_ROLES if r in self.bones}
        return out

    @classmethod
    def from_dict(cls, data: AbcMapping, *, source: str | None = None) -> BoneMap:
        where = check_header(data, FORMAT, VERSION, "bone map", source)
        bones = data.get("bones", {})
        if not isinstance(bones, AbcMapping) or not all(isinstance(v, str) for v in bones.values()):
            raise MappingError(f"\"bones\" must map roles to bone names{where}")
        preset = data.get("preset")
        rest = data.get("rest", "auto")
        if (preset is not None and not isinstance(preset, str)) or not isinstance(rest, str):
            raise MappingError(f"\"preset\" and \"rest\" must be strings{where}")
        try:
            return cls(dict(bones), preset, rest)
        except MappingError as exc:
            raise MappingError(f"{exc}{where}") from None


def save_bone_map(bone_map: BoneMap, path: str | os.PathLike[str]) -> None:
    """Write ``bone_map`` as JSON, atomically."""
    write_atomic(path, json.dumps(bone_map.to_dict(), indent=2) + "\n")


def load_bone_map(path: str | os.PathLike[str]) -> BoneMap:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise MappingError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except OSError as exc:
        raise MappingError(f"cannot read bone map {path}: {exc.strerror or exc}") from None
    return BoneMap.from_dict(data, source=str(path))


def _parse_rest(rest: str) -> tuple[str, float]:
    r = rest.strip().lower()
    if r in ("auto", "rest", "t"):
        return ("rest" if r == "t" else r), 0.0
    if r.startswith("a:") or r.startswith("a"):
        try:
            deg = float(r.split(":", 1)[1] if ":" in r else r[1:])
        except ValueError:
            deg = float("nan")
        if np.isfinite(deg) and -90.0 < deg < 90.0:
            return "a", deg
    raise MappingError(f"rest must be auto, rest, T or A:<degrees below horizontal>, got {rest!r}")


# --- roles ---------------------------------------------------------------------------------------------------------


def _lca(skeleton: Skeleton, a: int, b: int) -> int:
    return max(set(skeleton.ancestors(a)) & set(skeleton.ancestors(b)), default=-1)


def _path(skeleton: Skeleton, a: int, b: int) -> list[int] | None:
    """Joints from ancestor ``a`` down to ``b`` (both included), or None if ``a`` is not an ancestor of ``b``."""
    up = skeleton.ancestors(b)
    if a not in up:
        return None
    return up[:up.index(a) + 1][::-1]


def _reach(skeleton: Skeleton) -> Array:
    pos = skeleton.rest_positions()
    reach = np.zeros(len(skeleton))
    for j in range(len(skeleton) - 1, -1, -1):
        tip = skeleton.end_sites.get(j)
        own = float(np.linalg.norm(tip)) if tip is not None else 0.0
        kids = [reach[c] + float(np.linalg.norm(pos[c] - pos[j])) for c in skeleton.children(j)]
        reach[j] = max([own, *kids])
    return reach


def find_roles(skeleton: Skeleton, bone_map: BoneMap | None = None, *, allow_partial: bool = False,
               what: str = "the character") -> dict[str, int]:
    """Role → joint index for ``skeleton``: named by ``bone_map`` (its bones, else its preset), else by the best
    matching preset, else by :func:`suggest_layout`; structural roles (chest, neck, clavicles, toes) filled in.

    A required role that cannot be found raises :class:`MappingError` unless ``allow_partial``."""
    names = skeleton.names
    roles: dict[str, int] = {}
    if bone_map is not None and bone_map.preset:
        roles.update(presets.match_preset(skeleton, bone_map.preset))
    if bone_map is not None:
        for role, bone in bone_map.bones.items():
            if bone not in names:
                close = difflib.get_close_matches(bone, names, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise MappingError(f"the bone map names {bone!r} for {role}, but {what} has no such bone{hint}")
            roles[role] = names.index(bone)
    if bone_map is None or (not bone_map.preset and not bone_map.bones):
        _, found = presets.best_preset(skeleton)
        if set(REQUIRED_ROLES) - {"chest"} <= set(found):
            roles.update(found)
        else:
            try:
                layout = _layout_any_up(skeleton)
            except MappingError as exc:
                if not allow_partial:
                    raise MappingError(f"cannot find the humanoid bones of {what}: {exc}; give a bone map "
                                       "(--bone-map PRESET or MAP.json)") from None
                layout = {r: names[j] for r, j in found.items()}  # partial: what the best preset names
            roles.update({r: names.index(n) for r, n in layout.items()})
            taken = set(roles.values())
            roles.update({r: j for r, j in found.items() if r in OPTIONAL_ROLES and r not in roles and j not in taken})
    _structural_roles(skeleton, roles)
    missing = [r for r in REQUIRED_ROLES if r not in roles]
    if missing and not allow_partial:
        raise MappingError(f"{what} has no bone for {', '.join(missing)}; name them in a bone map, or allow a "
                           "partial map (--allow-partial)")
    _check_structure(skeleton, roles, what)
    return roles


def _layout_any_up(skeleton: Skeleton) -> dict[str, str]:
    """:func:`suggest_layout` with +Y up (BVH), else +Z up (Blender, some USD): the first that finds a body."""
    try:
        return suggest_layout(skeleton)
    except MappingError as first:
        try:
            return suggest_layout(skeleton, up=(0.0, 0.0, 1.0))
        except MappingError:
            raise first from None


def _structural_roles(skeleton: Skeleton, roles: dict[str, int]) -> None:
    if "chest" not in roles and "left_upper_arm" in roles and "right_upper_arm" in roles:
        chest = _lca(skeleton, roles["left_upper_arm"], roles["right_upper_arm"])
        if chest >= 0:
            roles["chest"] = chest
    chest = roles.get("chest")
    if chest is not None and "head" in roles and "neck" not in roles:
        path = _path(skeleton, chest, roles["head"])
        if path is not None and len(path) > 2:
            roles["neck"] = path[1]
    if roles.get("neck") == chest or (chest is not None and roles.get("neck") is not None
                                      and _path(skeleton, chest, roles["neck"]) is None):
        roles.pop("neck", None)  # Biped: the clavicles hang from the neck, which is then the chest
    reach = _reach(skeleton)
    for side in ("left", "right"):
        upper = roles.get(f"{side}_upper_arm")
        if chest is not None and upper is not None and f"{side}_shoulder" not in roles:
            path = _path(skeleton, chest, upper)
            if path is not None and len(path) > 2:
                roles[f"{side}_shoulder"] = path[1]
        foot = roles.get(f"{side}_foot")
        if foot is not None and f"{side}_toe" not in roles:
            kids = skeleton.children(foot)
            if kids:
                roles[f"{side}_toe"] = max(kids, key=lambda c: reach[c])


def _check_structure(skeleton: Skeleton, roles: dict[str, int], what: str) -> None:
    used: dict[int, str] = {}
    for role in HUMANOID_ROLES:
        j = roles.get(role)
        if j is None:
            continue
        if j in used:
            raise MappingError(f"{what}: bone {skeleton.names[j]!r} would serve both {used[j]} and {role}")
        used[j] = role
    for a, b in _CHAIN_ORDER:
        if a in roles and b in roles and _path(skeleton, roles[a], roles[b]) is None:
            raise MappingError(f"{what}: {b} bone {skeleton.names[roles[b]]!r} is not below the {a} bone "
                               f"{skeleton.names[roles[a]]!r}")


# The order roles follow down the tree (a chain links consecutive roles present in both skeletons).
_TRUNK = ("pelvis", "chest", "neck", "head")
_LIMBS = {side: (("chest", f"{side}_shoulder", f"{side}_upper_arm", f"{side}_forearm", f"{side}_hand"),
                 ("pelvis", f"{side}_thigh", f"{side}_shin", f"{side}_foot", f"{side}_toe"))
          for side in ("left", "right")}
_SEQUENCES = (_TRUNK, *(_LIMBS["left"]), *(_LIMBS["right"]))
_CHAIN_ORDER = tuple((a, b) for seq in _SEQUENCES for a, b in itertools.pairwise(seq))


_ARM_WORDS = ("shoulder", "upper_arm", "forearm", "hand")


# --- geometry helpers ----------------------------------------------------------------------------------------------


def _frame(up: Array, left: Array) -> Array:
    """A rotation matrix with columns (left, up, forward) from an up vector and a leftward vector."""
    u = up / np.linalg.norm(up)
    lft = left - (left @ u) * u
    n = np.linalg.norm(lft)
    if n < 1e-9:
        raise MappingError("cannot tell left from right: the hips and shoulders have no width")
    lft /= n
    return np.column_stack([lft, u, np.cross(lft, u)])


def _arc(a: Array, b: Array) -> Array:
    """The shortest rotation taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    d = float(a @ b)
    if d < -1 + 1e-9:
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        return quat.from_axis_angle(axis / np.linalg.norm(axis), np.pi)
    return quat.normalize(np.array([1.0 + d, *np.cross(a, b)]))


def _angle_deg(a: Array, b: Array) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _world(parents: NDArray[np.int64], local: Array) -> Array:
    out = np.empty_like(local)
    for j, p in enumerate(parents):
        out[j] = local[j] if p < 0 else quat.multiply(out[p], local[j])
    return out


def _posed_positions(skeleton: Skeleton, local: Array) -> Array:
    world = _world(skeleton.parents, local)
    pos = np.zeros((len(skeleton), 3))
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            pos[j] = pos[p] + quat.rotate(world[p], skeleton.offsets[j])
    return pos


@dataclass
class _Drive:
    parts: list[tuple[int, float]]   # (actor joint, slerp weight): whose world-rotation change the bone takes
    chain: _Chain
    chord: list[tuple[int, float]]   # (actor joint, weight): the actor's chord the bone points along (or empty)


@dataclass
class _Chain:
    roles: tuple[str, str]
    src: list[int]        # actor joints from the chain's start role down to (excluding) its end role
    src_u: Array          # each actor joint's segment start fraction, and the end (len(src) + 1)
    tgt: list[int]
    tgt_u: Array


def _fractions(pos: Array, path: list[int]) -> Array:
    seg = np.linalg.norm(np.diff(pos[path], axis=0), axis=1)
    total = float(seg.sum())
    return np.concatenate([[0.0], np.cumsum(seg)]) / total if total > 0 else np.linspace(0.0, 1.0, len(path))


# --- the retarget --------------------------------------------------------------------------------------------------


class Retarget:
    """Everything constant for one actor skeleton, one character and one bone map, set up once; then
    :meth:`animation` (bake) or :meth:`pose` (live frames) map actor motion onto the character.

    ``source_stance``: the actor's reference local rotations (J_actor, 4): default its rest (the stance the take
    was calibrated in when that is the rest). ``source_map``: roles of the actor (default: found like the
    character's). ``rest``: the character's rest alignment (module docstring; default the bone map's, else auto).
    """

    def __init__(self, source: Skeleton, target: Skeleton, bone_map: BoneMap | None = None, *,
                 source_map: BoneMap | None = None, source_stance: ArrayLike | None = None,
                 rest: str | ArrayLike | None = None, allow_partial: bool = False) -> None:
        self.source, self.target = source, target
        self.warnings: list[str] = []
        self.source_roles = find_roles(source, source_map, allow_partial=allow_partial, what="the actor skeleton")
        self.target_roles = find_roles(target, bone_map, allow_partial=allow_partial, what="the character")
        shared = [r for r in HUMANOID_ROLES if r in self.source_roles and r in self.target_roles]
        for name, have, other in (("character", self.target_roles, self.source_roles),
                                  ("actor skeleton", self.source_roles, self.target_roles)):
            lacking = [r for r in HUMANOID_ROLES if r in other and r not in have]
            if lacking:
                where = "follow their parents" if name == "character" else "keep their rest"
                self.warnings.append(f"the {name} has no {', '.join(lacking)}: "
                                     f"{'those bones of the actor are left out' if name == 'character' else ''}"
                                     f"{'' if name == 'character' else 'the character bones there ' + where}")
        if not {"pelvis", "chest"} <= set(shared):
            raise MappingError("retargeting needs a pelvis and a chest in both skeletons")
        self.roles = tuple(shared)
        s_stance = quat.identity((len(source),)) if source_stance is None else quat.normalize(
            np.asarray(source_stance, np.float64))
        if s_stance.shape != (len(source), 4):
            raise MappingError(f"the actor stance must be ({len(source)}, 4) local rotations, got {s_stance.shape}")
        self._s_ref_world = _world(source.parents, s_stance)
        s_pos = _posed_positions(source, s_stance)
        t_pos = target.rest_positions()
        # G: the actor's body frame → the character's.
        fs = self._body_frame(s_pos, self.source_roles)
        ft = self._body_frame(t_pos, self.target_roles)
        self.body_rotation = quat.from_matrix(ft @ fs.T)
        self._check_facing(source, s_pos, self.source_roles, fs, "actor skeleton")
        self._check_facing(target, t_pos, self.target_roles, ft, "character")
        self.leg_ratio = self._leg_length(target, self.target_roles) / self._leg_length(source, self.source_roles)
        self._s_up = fs[:, 1]
        self._s_frame = fs
        self._chains = self._build_chains(s_pos, t_pos)
        self._driven = self._driven_joints()
        rest_choice = (bone_map.rest if bone_map is not None else "auto") if rest is None else rest
        self.reference = self._reference(rest_choice, s_pos, t_pos)  # (J_t, 4) character reference locals
        self._t_ref_world = _world(target.parents, self.reference)
        self._t_ref_pos = _posed_positions(target, self.reference)
        self._s_ref_pos = s_pos
        self._plan()
        self.rest_offsets_deg = self._rest_offsets(s_pos, t_pos)
        declared = not (isinstance(rest_choice, str) and _parse_rest(rest_choice)[0] == "auto")
        self._check_alignment(s_pos, declared)
        pelvis = self.target_roles["pelvis"]
        self.output_skeleton = Skeleton(target.names, target.parents, target.offsets, target.end_sites,
                                        target.translated | (np.arange(len(target)) == pelvis))

    # -- set-up --

    @staticmethod
    def _body_frame(pos: Array, roles: dict[str, int]) -> Array:
        up = pos[roles["chest"]] - pos[roles["pelvis"]]
        for a, b in (("left_thigh", "right_thigh"), ("left_upper_arm", "right_upper_arm")):
            if a in roles and b in roles:
                return _frame(up, pos[roles[a]] - pos[roles[b]])
        raise MappingError("cannot tell left from right: no thighs or upper arms on both sides")

    def _check_facing(self, skeleton: Skeleton, pos: Array, roles: dict[str, int], frame: Array, what: str) -> None:
        toes = [(roles[f"{s}_foot"], roles[f"{s}_toe"]) for s in ("left", "right")
                if f"{s}_foot" in roles and f"{s}_toe" in roles]
        if not toes:
            return
        fwd = np.mean([pos[t] - pos[f] for f, t in toes], axis=0)
        fwd -= (fwd @ frame[:, 1]) * frame[:, 1]
        if np.linalg.norm(fwd) > 1e-6 and fwd @ frame[:, 2] < -0.5 * np.linalg.norm(fwd):
            self.warnings.append(f"the {what}'s toes point backwards from its body frame: left and right look "
                                 "swapped in its bone map")

    @staticmethod
    def _leg_length(skeleton: Skeleton, roles: dict[str, int]) -> float:
        pos = skeleton.rest_positions()
        lengths = []
        for s in ("left", "right"):
            keys = [f"{s}_thigh", f"{s}_shin", f"{s}_foot"]
            if all(k in roles for k in keys):
                lengths.append(sum(float(np.linalg.norm(pos[roles[b]] - pos[roles[a]]))
                                   for a, b in itertools.pairwise(keys)))
        if not lengths or max(lengths) <= 0:
            return float(skeleton.height()) or 1.0
        return float(np.mean(lengths))

    def _build_chains(self, s_pos: Array, t_pos: Array) -> list[_Chain]:
        chains = []
        for seq in _SEQUENCES:
            keys = [r for r in seq if r in self.roles]
            for a, b in itertools.pairwise(keys):
                sp = _path(self.source, self.source_roles[a], self.source_roles[b])
                tp = _path(self.target, self.target_roles[a], self.target_roles[b])
                if sp is None or tp is None:
                    continue
                chains.append(_Chain((a, b), sp[:-1], _fractions(s_pos, sp), tp[:-1], _fractions(t_pos, tp)))
            last = keys[-1] if keys else None
            if last in ("head", "left_hand", "right_hand", "left_foot", "right_foot", "left_toe", "right_toe"):
                s, t = self.source_roles[last], self.target_roles[last]
                chains.append(_Chain((last, ""), [s], np.array([0.0, 1.0]), [t], np.array([0.0, 1.0])))
        return chains

    def _driven_joints(self) -> dict[int, _Drive]:
        """Character joint → how it is driven: the actor joints whose world-rotation changes it takes (slerped by
        arc-length fraction) and, inside a chain, the actor chord its bone must point along."""
        driven: dict[int, _Drive] = {}
        for c in self._chains:
            mids_s = 0.5 * (c.src_u[:-1] + c.src_u[1:])
            terminal = c.roles[1] == ""
            s_path = c.src if terminal else [*c.src, self.source_roles[c.roles[1]]]
            for k, t in enumerate(c.tgt):
                if t in driven:
                    continue  # the pelvis and chest start several chains: the trunk's drives them
                u = 0.5 * (c.tgt_u[k] + c.tgt_u[k + 1])
                i = int(np.searchsorted(mids_s, u, side="right")) - 1
                if k == 0 or i < 0:
                    parts = [(c.src[0], 1.0)]
                elif i >= len(mids_s) - 1:
                    parts = [(c.src[-1], 1.0)]
                else:
                    w = float((u - mids_s[i]) / (mids_s[i + 1] - mids_s[i]))
                    parts = [(c.src[i], 1.0 - w), (c.src[i + 1], w)]
                chord: list[tuple[int, float]] = []
                if not terminal and (len(s_path) > 2 or len(c.tgt) > 1):
                    for x, sign in ((c.tgt_u[k], -1.0), (c.tgt_u[k + 1], 1.0)):
                        i0, w0 = _along_weights(c.src_u, float(x))
                        chord += [(s_path[i0], sign * (1.0 - w0)), (s_path[i0 + 1], sign * w0)]
                driven[t] = _Drive(parts, c, chord)
        driven.pop(self.target_roles["pelvis"], None)
        self._pelvis_source = self.source_roles["pelvis"]
        return driven

    def _desired(self, c: _Chain, k: int, s_pos: Array, t_pos: Array,
                 t_world: Array | None = None) -> tuple[Array, Array] | None:
        """(character rest direction, actor reference direction in the character's frame) of the chain's k-th
        character bone; None for a bone of no length."""
        g = self.body_rotation
        if c.roles[1] == "":  # terminal bone: toward its main child or end site
            sv = _tip_vector(self.source, s_pos, c.src[0], self._s_ref_world)
            tv = _tip_vector(self.target, t_pos, c.tgt[0], t_world)
            if sv is None or tv is None:
                return None
            return tv, quat.rotate(g, sv)
        t_path = [*c.tgt, self.target_roles[c.roles[1]]]
        s_path = [*c.src, self.source_roles[c.roles[1]]]
        tv = t_pos[t_path[k + 1]] - t_pos[t_path[k]]
        if np.linalg.norm(tv) < 1e-9:
            return None
        a = _along(s_pos[s_path], c.src_u, c.tgt_u[k])
        b = _along(s_pos[s_path], c.src_u, c.tgt_u[k + 1])
        sv = b - a
        if np.linalg.norm(sv) < 1e-9:
            return None
        return tv, quat.rotate(g, sv)

    def _reference(self, rest: str | ArrayLike, s_pos: Array, t_pos: Array) -> Array:
        n = len(self.target)
        if not isinstance(rest, str):
            ref = quat.normalize(np.asarray(rest, np.float64))
            if ref.shape != (n, 4):
                raise MappingError(f"a chosen character pose must be ({n}, 4) local rotations, got {ref.shape}")
            return ref
        mode, deg = _parse_rest(rest)
        ref = self._align(mode, deg, s_pos, t_pos, quat.identity())
        # Turn the pelvis so the aligned character's body frame is the actor's (its spine above the pelvis bone
        # was re-aligned, which moves its chest), then align again below it.
        pelvis = self.target_roles["pelvis"]
        want = quat.to_matrix(self.body_rotation) @ self._s_frame
        for _ in range(8):  # each turn moves the chest a little less; a few rounds converge
            posed = _posed_positions(self.target, ref)
            turn = quat.from_matrix(want @ self._body_frame(posed, self.target_roles).T)
            if quat.angle_between(turn, quat.identity()) < 1e-5:
                break
            ref = self._align(mode, deg, s_pos, t_pos, turn, _world(self.target.parents, ref)[pelvis])
        return ref

    def _align(self, mode: str, deg: float, s_pos: Array, t_pos: Array, turn: Array,
               pelvis_world: Array | None = None) -> Array:
        n = len(self.target)
        ref = quat.identity((n,))
        up = quat.rotate(self.body_rotation, self._s_up)
        world = quat.identity((n,))
        pelvis = self.target_roles["pelvis"]
        for j, p in enumerate(self.target.parents):
            parent_world = world[p] if p >= 0 else quat.identity()
            world[j] = parent_world
            if j == pelvis and pelvis_world is not None:
                world[j] = quat.multiply(turn, pelvis_world)
            entry = self._driven.get(j)
            if entry is not None:
                c = entry.chain
                k = c.tgt.index(j)
                d = self._desired(c, k, s_pos, t_pos)
                arm = any(w in c.roles[0] for w in _ARM_WORDS)
                if d is not None and arm and mode != "auto":  # declared: the arms are as the declaration says
                    if mode == "a" and c.roles[0].endswith("upper_arm"):
                        axis = np.cross(quat.rotate(parent_world, d[0]), up)
                        if np.linalg.norm(axis) > 1e-9:
                            raise_ = quat.from_axis_angle(axis / np.linalg.norm(axis), np.radians(deg))
                            world[j] = quat.multiply(raise_, parent_world)
                elif d is not None:
                    tv, want = d
                    swing = _arc(quat.rotate(parent_world, tv), want)
                    world[j] = quat.multiply(swing, parent_world)
                    if j == self.target_roles["chest"]:
                        world[j] = quat.multiply(self._lateral_twist(world[j], t_pos, s_pos), world[j])
            ref[j] = quat.multiply(quat.conjugate(parent_world), world[j])
        return ref

    def _lateral_twist(self, chest_world: Array, t_pos: Array, s_pos: Array) -> Array:
        """The twist about the chest's own axis that lines the character's shoulders up with the actor's."""
        sides = ("left_upper_arm", "right_upper_arm")
        if not all(r in self.roles for r in sides):
            return quat.identity()
        c = self.target_roles["chest"]
        tv = quat.rotate(chest_world, t_pos[self.target_roles[sides[0]]] - t_pos[self.target_roles[sides[1]]])
        sv = quat.rotate(self.body_rotation, s_pos[self.source_roles[sides[0]]] - s_pos[self.source_roles[sides[1]]])
        nxt = self._chain_axis(c, chest_world, t_pos)
        if nxt is None:
            return quat.identity()
        tv -= (tv @ nxt) * nxt
        sv -= (sv @ nxt) * nxt
        if np.linalg.norm(tv) < 1e-9 or np.linalg.norm(sv) < 1e-9:
            return quat.identity()
        return _arc(tv, sv)

    def _chain_axis(self, j: int, world: Array, t_pos: Array) -> Array | None:
        entry = self._driven.get(j)
        if entry is None:
            return None
        c = entry.chain
        end = self.target_roles.get(c.roles[1]) if c.roles[1] else None
        nxt = c.tgt[1] if len(c.tgt) > 1 else end
        if nxt is None:
            return None
        v = quat.rotate(world, t_pos[nxt] - t_pos[j])
        n = np.linalg.norm(v)
        return v / n if n > 1e-9 else None

    def _own_chains(self) -> list[_Chain]:
        """The chains whose start bone they align (the pelvis and chest start several; the trunk's aligns them)."""
        return [c for c in self._chains if c.tgt[0] in self._driven and self._driven[c.tgt[0]].chain is c]

    def _rest_offsets(self, s_pos: Array, t_pos: Array) -> dict[str, float]:
        """Angle (degrees) between each key bone's direction in the character's rest and in the actor's stance."""
        out = {}
        for c in self._own_chains():
            d = self._desired(c, 0, s_pos, t_pos)
            if d is not None:
                out[c.roles[0]] = _angle_deg(*d)
        return out

    def _check_alignment(self, s_pos: Array, declared: bool) -> None:
        ref_pos = self._t_ref_pos
        doubtful = []
        for c in self._own_chains():
            d = self._desired(c, 0, s_pos, ref_pos, self._t_ref_world)
            if d is None:
                continue
            off = _angle_deg(*d)
            if off > DOUBT_DEG:
                doubtful.append(f"{c.roles[0]} {off:.0f}°")
        if doubtful:
            how = "the declared character rest" if declared else "the aligned character rest"
            self.warnings.append(f"{how} differs from the actor's stance: {', '.join(doubtful)} (rest alignment "
                                 "doubtful: check the bone map or declare the rest)")
        big = [f"{r} {a:.0f}°" for r, a in self.rest_offsets_deg.items()
               if a > (100.0 if "arm" in r or "shoulder" in r else 60.0)]
        if big and not declared:
            self.warnings.append(f"the character's rest is far from the actor's stance at {', '.join(big)}: the "
                                 "bone map may be wrong there")

    # -- mapping motion --

    def describe(self) -> str:
        """One line: what was mapped and how the rest was aligned."""
        arms = [self.rest_offsets_deg.get(f"{s}_upper_arm") for s in ("left", "right")]
        arms_txt = ""
        if all(a is not None for a in arms):
            arms_txt = f"; character rest arms {np.mean(arms):.0f}° from the actor's stance"
        return (f"retarget {len(self.roles)} roles onto {len(self._driven)} of {len(self.target)} character bones, "
                f"legs ×{self.leg_ratio:.3g}{arms_txt}")

    def _plan(self) -> None:
        """Index arrays for :meth:`pose`: every driven bone at once, the others level by level of the tree."""
        pelvis = self.target_roles["pelvis"]
        drive = {pelvis: _Drive([(self._pelvis_source, 1.0)], self._chains[0], []), **self._driven}
        dj = np.array(sorted(drive), np.int64)
        self._p_driven = dj
        self._p_a = np.array([drive[j].parts[0][0] for j in dj], np.int64)
        self._p_b = np.array([drive[j].parts[-1][0] for j in dj], np.int64)
        self._p_w = np.array([drive[j].parts[1][1] if len(drive[j].parts) == 2 else 0.0 for j in dj])
        chorded = [k for k, j in enumerate(dj) if drive[j].chord]
        weights = np.zeros((len(chorded), len(self.source)))
        for row, k in enumerate(chorded):
            for src, w in drive[dj[k]].chord:
                weights[row, src] += w
        self._p_chorded, self._p_chord_w = np.array(chorded, np.int64), weights
        self._p_chord_ref = weights @ self._s_ref_pos
        g = self.body_rotation
        self._p_right = quat.multiply(quat.conjugate(g)[None], self._t_ref_world[dj])
        self._s_levels = _levels(self.source.parents, np.ones(len(self.source), bool))
        undriven = np.ones(len(self.target), bool)
        undriven[dj] = False
        self._t_levels = _levels(self.target.parents, undriven)

    def pose(self, rotations: ArrayLike, translations: ArrayLike | None = None) -> tuple[Array, Array]:
        """Actor local rotations (F, J_actor, 4) and translations (F, J_actor, 3; default its rest offsets)
        → character local rotations (F, J_char, 4) and local translations (F, J_char, 3). Vectorised over the
        frames and over each level of the trees (a live frame is a few dozen small array operations)."""
        rot = quat.normalize(np.asarray(rotations, np.float64))
        if rot.ndim == 2:
            rot = rot[None]
        n, js = rot.shape[:2]
        if translations is None:
            tr = np.broadcast_to(self.source.offsets, (n, js, 3))
        else:
            tr = np.asarray(translations, np.float64).reshape(n, js, 3)
        sp = self.source.parents
        world_s = np.empty_like(rot)
        pos_s = np.empty((n, js, 3))
        for level in self._s_levels:
            par = sp[level]
            root = par < 0
            if root.all():
                world_s[:, level], pos_s[:, level] = rot[:, level], tr[:, level]
                continue
            world_s[:, level] = quat.multiply(world_s[:, par], rot[:, level])
            pos_s[:, level] = pos_s[:, par] + quat.rotate(world_s[:, par], tr[:, level])
        delta_s = quat.multiply(world_s, quat.conjugate(self._s_ref_world)[None])
        d = quat.slerp(delta_s[:, self._p_a], delta_s[:, self._p_b], self._p_w)
        if self._p_chorded.size:  # point the bones along the actor's chords over the same stretch of the chain
            k = self._p_chorded
            cur = np.einsum("kj,fjc->fkc", self._p_chord_w, pos_s)
            d[:, k] = quat.multiply(quat.arc(quat.rotate(d[:, k], self._p_chord_ref[None]), cur), d[:, k])
        jt = len(self.target)
        world = np.empty((n, jt, 4))
        world[:, self._p_driven] = quat.multiply(quat.multiply(self.body_rotation, d), self._p_right[None])
        tp = self.target.parents
        for level in self._t_levels:
            par = tp[level]
            if (par < 0).all():
                world[:, level] = self.reference[level]
            else:
                world[:, level] = quat.multiply(world[:, par], self.reference[level][None])
        local = np.empty_like(world)
        roots = tp < 0
        local[:, roots] = world[:, roots]
        kids = np.flatnonzero(~roots)
        local[:, kids] = quat.multiply(quat.conjugate(world[:, tp[kids]]), world[:, kids])
        if n > 1:
            local = quat.make_continuous(local, axis=0)
        trans = np.broadcast_to(self.target.offsets, (n, jt, 3)).copy()
        pelvis = self.target_roles["pelvis"]
        t_ref = self._t_ref_pos
        moved = pos_s[:, self._pelvis_source] - self._s_ref_pos[self._pelvis_source]
        p_world = t_ref[pelvis] + self.leg_ratio * quat.rotate(self.body_rotation, moved)
        parent = int(tp[pelvis])
        if parent >= 0:
            trans[:, pelvis] = quat.rotate(quat.conjugate(self._t_ref_world[parent]), p_world - t_ref[parent])
        else:
            trans[:, pelvis] = p_world
        return local, trans

    def animation(self, anim: Animation) -> Animation:
        """The actor's animation on the character (same frames and rate)."""
        if tuple(anim.skeleton.names) != tuple(self.source.names):
            raise MappingError("the animation is not of the actor skeleton this retarget was built for")
        local, trans = self.pose(anim.rotations, anim.translations)
        return Animation(self.output_skeleton, local, trans, anim.rate_hz)


def _along(points: Array, u: Array, x: float) -> Array:
    """The point at arc fraction ``x`` of a polyline with vertex fractions ``u``."""
    i = int(np.clip(np.searchsorted(u, x, side="right") - 1, 0, len(points) - 2))
    span = u[i + 1] - u[i]
    w = 0.0 if span <= 0 else (x - u[i]) / span
    return points[i] * (1 - w) + points[i + 1] * w


def _levels(parents: NDArray[np.int64], chosen: NDArray[np.bool_]) -> list[NDArray[np.int64]]:
    """The chosen joints grouped by depth (roots first; within a group none is another's ancestor), each group
    split so its members' parents are either all roots-to-be or all joints of earlier groups."""
    depth = np.zeros(len(parents), np.int64)
    for j, p in enumerate(parents):
        depth[j] = 0 if p < 0 else depth[p] + 1
    out = []
    for d in range(int(depth.max()) + 1 if len(parents) else 0):
        level = np.flatnonzero((depth == d) & chosen)
        if level.size:
            roots = level[parents[level] < 0]
            kids = level[parents[level] >= 0]
            out += [x for x in (roots, kids) if x.size]
    return out


def _along_weights(u: Array, x: float) -> tuple[int, float]:
    """The point at arc fraction ``x`` of a polyline with vertex fractions ``u`` is ``(1 - w) P[i] + w P[i + 1]``."""
    i = int(np.clip(np.searchsorted(u, x, side="right") - 1, 0, len(u) - 2))
    span = u[i + 1] - u[i]
    return i, (0.0 if span <= 0 else float((x - u[i]) / span))


def _tip_vector(skeleton: Skeleton, pos: Array, j: int, world: Array | None) -> Array | None:
    """Direction a terminal bone points in a pose: toward its farthest-reaching child, else its end site."""
    kids = skeleton.children(j)
    if kids:
        reach = _reach(skeleton)
        c = max(kids, key=lambda k: reach[k] + float(np.linalg.norm(pos[k] - pos[j])))
        v = pos[c] - pos[j]
    elif j in skeleton.end_sites:
        v = skeleton.end_sites[j] if world is None else quat.rotate(world[j], skeleton.end_sites[j])
    else:
        return None
    return v if np.linalg.norm(v) > 1e-9 else None


#: Segments between role joints whose directions :func:`limb_directions` measures.
LIMB_SEGMENTS: tuple[tuple[str, str], ...] = (
    ("neck", "head"),
    *((f"{s}_{a}", f"{s}_{b}") for s in ("left", "right")
      for a, b in (("upper_arm", "forearm"), ("forearm", "hand"), ("thigh", "shin"), ("shin", "foot"),
                   ("foot", "toe"))),
)


def limb_directions(positions: ArrayLike, roles: dict[str, int],
                    segments: tuple[tuple[str, str], ...] = LIMB_SEGMENTS) -> dict[tuple[str, str], Array]:
    """Unit direction (F, 3) of each segment between role joints, in a body frame built from joint positions
    (up: pelvis → chest joint; left: the hips' right → left thigh joint line, made square to up), so rolls,
    rests, units and proportions do not matter: what a retarget must preserve. ``positions``: (F, J, 3) joint
    world positions (forward kinematics). A ``("neck", "head")`` segment falls back to the chest where there is
    no neck."""
    pos = np.asarray(positions, np.float64)
    up = pos[:, roles["chest"]] - pos[:, roles["pelvis"]]
    up /= np.linalg.norm(up, axis=-1, keepdims=True)
    left = pos[:, roles["left_thigh"]] - pos[:, roles["right_thigh"]]
    left = left - np.sum(left * up, axis=-1, keepdims=True) * up
    left /= np.linalg.norm(left, axis=-1, keepdims=True)
    fwd = np.cross(left, up)
    out = {}
    for a, b in segments:
        a_ = "chest" if a == "neck" and a not in roles else a
        if a_ not in roles or b not in roles:
            continue
        v = pos[:, roles[b]] - pos[:, roles[a_]]
        v = np.stack([np.sum(v * left, -1), np.sum(v * up, -1), np.sum(v * fwd, -1)], axis=-1)
        out[(a, b)] = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    return out


def direction_errors_deg(a: dict[tuple[str, str], Array], b: dict[tuple[str, str], Array]) -> Array:
    """Angles (F, K) between the directions of the segments both measured."""
    keys = [k for k in a if k in b]
    return np.stack([np.degrees(np.arccos(np.clip(np.sum(a[k] * b[k], -1), -1.0, 1.0))) for k in keys], axis=1)


def read_character(path: str | os.PathLike[str]) -> tuple[Skeleton, float]:
    """A character's skeleton from a BVH or USD file, and the metres per unit its lengths are in (a USD stage's
    ``metersPerUnit``; 0.01 for BVH, the centimetre habit), for writing the retargeted take in the same units."""
    from orient2_core.formats.exporters import USD_SUFFIXES, read_animation

    skeleton = read_animation(path).skeleton
    if Path(path).suffix.lower() in USD_SUFFIXES:
        from pxr import Usd, UsdGeom

        stage = Usd.Stage.Open(str(path))
        return skeleton, float(UsdGeom.GetStageMetersPerUnit(stage))
    return skeleton, 0.01


def retarget_animation(anim: Animation, character: Skeleton, bone_map: BoneMap | None = None, *,
                       allow_partial: bool = False) -> tuple[Animation, Retarget]:
    """``anim`` (the actor's) on ``character``; returns the animation and the :class:`Retarget` (warnings)."""
    rt = Retarget(anim.skeleton, character, bone_map, allow_partial=allow_partial)
    return rt.animation(anim), rt
