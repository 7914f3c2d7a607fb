"""Which device sits on which joint: the device→joint mapping, its JSON file, validation, and auto-suggestion.

A :class:`Mapping` maps device ids (the radio addresses, ints) to joint names of one skeleton, each with an
optional *role* of the standard 15-device full-body layout (:data:`ROLES`). A device on joint ``J`` measures the
segment that ``J``'s rotation moves (the bone from ``J`` to its child): "left_thigh" is the hip joint
(``LeftUpLeg``), "left_shin" the knee (``LeftLeg``), "left_foot" the ankle (``LeftFoot``).

:func:`suggest_layout` finds the 15 role joints of a humanoid skeleton:

0. **By naming preset** (:mod:`orient2_core.body.presets`, the one table of known conventions): when a preset
   names every role but the chest in a consistent tree (Rigify's metarig ``spine.006`` head, its generated rig's
   ``DEF-`` bones, VRM ``J_Bip_*``, ...), the chest being the joint where the arms meet.
1. **By name** (CMU, MotionBuilder/HumanIK, Mixamo ``mixamorig:``, 3ds Max Biped ``Bip01 L Calf``, Unreal
   ``calf_l``, DAZ ``lShin``, ...): a name splits into a side (Left/L/l/_l/.L/Right/...) and a base word; the
   *middle* bone of each limb is the anchor, because its names are unambiguous across styles (ForeArm, LowerArm,
   Elbow; Leg, Calf, Shin, Knee, LowerLeg). The upper bone is the anchor's parent and the extremity its main child,
   skipping twist/roll bones, so ``LeftShoulder`` meaning the clavicle (CMU) or the upper arm (other exports) is
   resolved by structure, not by guessing. The head is the joint named ``Head``.
2. **By topology** where names are unfamiliar: the feet are the lowest leaf tips of two subtrees that meet high
   above them, the head the highest leaf tip, the pelvis the joint where the leg and head paths meet, the arms the
   two farthest-reaching subtrees branching off the pelvis→head path. In each limb chain the upper and middle
   bones are the two consecutive long bones (largest ``min`` of consecutive lengths); the extremity follows.
   Left/right is the sign of the lateral offset, lateral = up × forward, forward read from the feet (toes point
   forward; +Z when the feet give no direction), up = +Y (BVH).

In both, the pelvis is the joint where both legs and the spine meet, and the chest is the spine joint where the
two arms meet (the lowest common ancestor of the upper arms).

:func:`suggest_mapping` puts that layout on any number of devices: with fewer than 15 the roles fill in
:data:`PRIORITY` order (the trunk, then the limbs from the body out), devices beyond 15 are left unmapped to be
mapped by hand; :meth:`Mapping.summary` says both.

File format (``docs/mapping.md``): JSON, saved beside the skeleton as ``<skeleton stem>.map.json``.
"""

from __future__ import annotations

import difflib
import itertools
import json
import os
import re
from collections.abc import Iterable, Sequence
from collections.abc import Mapping as AbcMapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orient2_core.body import presets
from orient2_core.errors import MappingError
from orient2_core.files import write_atomic
from orient2_core.model.skeleton import Skeleton

__all__ = [
    "FORMAT",
    "PRIORITY",
    "ROLES",
    "Mapping",
    "check_header",
    "default_mapping_path",
    "load_mapping",
    "save_mapping",
    "suggest_layout",
    "suggest_mapping",
]

FORMAT = "orient2-mapping"
VERSION = 1

#: The standard 15-device full-body layout, in the order suggested device ids are handed out (the required roles of
#: the humanoid presets).
ROLES: tuple[str, ...] = presets.REQUIRED_ROLES


#: The order roles are filled when fewer than 15 devices are given: the trunk, then legs and arms from the body
#: out (each pair left first), extremities last, so each added device refines the pose most.
PRIORITY: tuple[str, ...] = (
    "pelvis", "chest", "head",
    "left_thigh", "right_thigh", "left_shin", "right_shin",
    "left_upper_arm", "right_upper_arm", "left_forearm", "right_forearm",
    "left_foot", "right_foot", "left_hand", "right_hand",
)  # fmt: skip


def check_header(data: object, fmt: str, version: int, what: str, source: str | None) -> str:
    """Refuse a JSON document that is not ``fmt`` at ``version`` (:class:`MappingError` naming ``what`` and
    ``source``); returns the `` in SOURCE`` suffix for the caller's own messages."""
    where = f" in {source}" if source else ""
    if not isinstance(data, AbcMapping) or data.get("format") != fmt:
        raise MappingError(f"not an orient2 {what}{where} (expected \"format\": \"{fmt}\")")
    if data.get("version") != version:
        raise MappingError(f"unsupported {what} version {data.get('version')!r}{where} (this reads {version})")
    return where


@dataclass(frozen=True)
class Mapping:
    """Device id → joint name (``joints``), with the layout role of each device where known (``roles``)."""

    joints: dict[int, str]
    roles: dict[int, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        joints = {_device_id(d): str(j) for d, j in self.joints.items()}
        roles = {_device_id(d): str(r) for d, r in self.roles.items()}
        extra = sorted(set(roles) - set(joints))
        if extra:
            raise MappingError(f"roles given for unmapped devices {extra}")
        bad = sorted({r for r in roles.values() if r not in ROLES})
        if bad:
            raise MappingError(f"unknown role(s) {', '.join(bad)}; known roles: {', '.join(ROLES)}")
        seen: dict[str, int] = {}
        for d, j in joints.items():
            if j in seen:
                raise MappingError(f"joint {j!r} is mapped twice (devices {seen[j]} and {d})")
            seen[j] = d
        object.__setattr__(self, "joints", dict(sorted(joints.items())))
        object.__setattr__(self, "roles", dict(sorted(roles.items())))

    @property
    def device_ids(self) -> tuple[int, ...]:
        return tuple(self.joints)

    @property
    def unmapped_roles(self) -> tuple[str, ...]:
        """Layout roles no device carries, in :data:`PRIORITY` order (all of them for a mapping without roles)."""
        have = set(self.roles.values())
        return tuple(r for r in PRIORITY if r not in have)

    def summary(self, device_ids: Iterable[int] = ()) -> str:
        """One line for a user: how many devices are mapped, which roles have no device, and which of
        ``device_ids`` (e.g. the devices discovered) are left unmapped."""
        parts = [f"mapped {len(self.joints)} device{'s' if len(self.joints) != 1 else ''}"]
        if self.roles and self.unmapped_roles:
            parts.append(f"no device for {', '.join(self.unmapped_roles)} (those joints follow their parents)")
        extra = sorted({_device_id(d) for d in device_ids} - set(self.joints))
        if extra:
            parts.append(f"device{'s' if len(extra) > 1 else ''} {', '.join(map(str, extra))} left unmapped "
                         "(map by hand)")
        return "; ".join(parts)

    def joint_indices(self, skeleton: Skeleton) -> NDArray[np.int64]:
        """Joint index of each device, in :attr:`device_ids` order (validates the joints first)."""
        self.validate(skeleton)
        return np.array([skeleton.index(j) for j in self.joints.values()], dtype=np.int64)

    def validate(self, skeleton: Skeleton, required: Iterable[str] = ()) -> None:
        """Raise :class:`MappingError` for joints not in ``skeleton`` or ``required`` joints left unmapped."""
        if not self.joints:
            raise MappingError("the mapping maps no device")
        for d, j in self.joints.items():
            if j not in skeleton.names:
                close = difflib.get_close_matches(j, skeleton.names, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise MappingError(f"device {d} is mapped to unknown joint {j!r}{hint}")
        missing = [j for j in required if j not in self.joints.values()]
        if missing:
            raise MappingError(f"required joint(s) not mapped to any device: {', '.join(missing)}")

    def to_dict(self) -> dict:
        devices = [{"device": d, "joint": j, **({"role": self.roles[d]} if d in self.roles else {})}
                   for d, j in self.joints.items()]
        return {"format": FORMAT, "version": VERSION, "devices": devices}

    @classmethod
    def from_dict(cls, data: AbcMapping, *, source: str | None = None) -> Mapping:
        where = check_header(data, FORMAT, VERSION, "mapping", source)
        joints: dict[int, str] = {}
        roles: dict[int, str] = {}
        entries = data.get("devices")
        if not isinstance(entries, list):
            raise MappingError(f"\"devices\" must be a list{where}")
        for k, entry in enumerate(entries):
            if not isinstance(entry, AbcMapping) or "device" not in entry or "joint" not in entry:
                raise MappingError(f"devices[{k}]{where} needs \"device\" and \"joint\"")
            d = _device_id(entry["device"])
            if d in joints:
                raise MappingError(f"device {d} appears twice{where}")
            joints[d] = str(entry["joint"])
            if "role" in entry:
                roles[d] = str(entry["role"])
        return cls(joints, roles)


def _device_id(d: object) -> int:
    """A device id as an int: only integers are ids (``"1"``, ``1.5``, ``1.0`` and ``true`` are refused, not
    coerced: a mapping file that says something else than it means is an error, never a guess)."""
    if isinstance(d, bool) or not isinstance(d, int | np.integer):
        raise MappingError(f"device id {d!r} is not an integer (write it as a JSON number without quotes, e.g. 3)")
    value = int(d)
    if value < 0:
        raise MappingError(f"device id {value} is negative")
    return value


def default_mapping_path(skeleton_path: str | os.PathLike[str]) -> Path:
    """Where the mapping of a skeleton file lives: ``clip.bvh`` → ``clip.map.json`` beside it."""
    p = Path(skeleton_path)
    return p.with_name(p.stem + ".map.json")


def save_mapping(mapping: Mapping, path: str | os.PathLike[str]) -> None:
    """Write ``mapping`` as JSON (atomically, :func:`orient2_core.files.write_atomic`: a full disk or a crash
    leaves the previous file)."""
    write_atomic(path, json.dumps(mapping.to_dict(), indent=2) + "\n")


def load_mapping(path: str | os.PathLike[str], skeleton: Skeleton | None = None) -> Mapping:
    """Read a mapping file; with ``skeleton``, also validate it against that skeleton."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise MappingError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MappingError(f"{path}: cannot read the mapping: {getattr(exc, 'strerror', None) or exc}") from None
    mapping = Mapping.from_dict(data, source=str(path))
    if skeleton is not None:
        mapping.validate(skeleton)
    return mapping


def suggest_mapping(skeleton: Skeleton, device_ids: Iterable[int] | None = None) -> Mapping:
    """The full-body layout of :func:`suggest_layout` for the given devices (default: ids 1..15).

    Any number of devices: the roles filled are the first ``len(device_ids)`` of :data:`PRIORITY` (all 15 when
    there are 15 or more), and the devices are handed out in :data:`ROLES` order among them (in the order given).
    With fewer than 15, the other roles stay unmapped (:attr:`Mapping.unmapped_roles`; their joints follow their
    parents when posing); with more, the devices after the 15th are left unmapped, to be mapped by hand.
    :meth:`Mapping.summary` says both in one line.
    """
    ids = list(range(1, len(ROLES) + 1)) if device_ids is None else [_device_id(d) for d in device_ids]
    if not ids:
        raise MappingError("suggesting a mapping needs at least one device id")
    twice = sorted({d for d in ids if ids.count(d) > 1})
    if twice:
        raise MappingError(f"device ids must be distinct; given more than once: {twice}")
    layout = suggest_layout(skeleton)
    chosen = set(PRIORITY[:len(ids)])
    roles = [r for r in ROLES if r in chosen]
    return Mapping({d: layout[r] for d, r in zip(ids, roles, strict=False)}, dict(zip(ids, roles, strict=False)))


# --- names -----------------------------------------------------------------------------------------------------

_TOKEN = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
_BODY_WORDS = ("hand", "foot", "arm", "forearm", "leg", "upleg", "shin", "thigh", "calf", "knee", "elbow", "wrist",
               "ankle", "shoulder", "shldr", "collar", "clavicle", "hip", "toe", "thumb", "finger", "fingers", "index",
               "upperarm", "lowerarm", "uparm", "loarm", "upperleg", "lowerleg", "heel", "ball")
_IGNORED = {"bip", "mixamorig", "def", "jnt"}
_MIDDLE = {"arm": ("forearm", "lowerarm", "loarm", "lowarm", "elbow"),
           "leg": ("calf", "shin", "knee", "lowerleg", "loleg", "lowleg", "crus")}
_TWIST = ("twist", "roll")


def _split_name(name: str) -> tuple[str | None, str]:
    """(side 'L'/'R'/None, lower-case base word without side, namespace or rig prefix)."""
    name = name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]
    tokens = [t.lower() for t in _TOKEN.findall(name)]
    side = None
    base: list[str] = []
    for t in tokens:
        if t in ("left", "l") and side is None:
            side = "L"
        elif t in ("right", "r") and side is None:
            side = "R"
        elif t[:1] in ("l", "r") and t[1:] in _BODY_WORDS and side is None:
            side = "L" if t[0] == "l" else "R"
            base.append(t[1:])
        elif t not in _IGNORED and not t.isdigit():
            base.append(t)
        elif t.isdigit() and base:
            base.append(t)  # keep "spine1", drop "bip01"
    return side, "".join(base)


def _without_common_prefix(names: Sequence[str]) -> list[str]:
    """Names without a prefix every joint shares up to a separator ("Character1_", "mixamorig:", "DEF-")."""
    prefix = os.path.commonprefix(list(names)) if len(names) > 1 else ""  # noqa: RUF071 (characters, not paths)
    cut = max(prefix.rfind(c) for c in "_:| .-") + 1
    return [n[cut:] or n for n in names]


def _is_twist(base: str) -> bool:
    return any(w in base for w in _TWIST)


def _is_middle(limb: str, base: str) -> bool:
    if _is_twist(base):
        return False
    if limb == "leg" and base == "leg":
        return True
    return any(w in base for w in _MIDDLE[limb])


# --- structure ---------------------------------------------------------------------------------------------------


class _Tree:
    """Rest geometry and tree queries of a skeleton, for the layout search."""

    def __init__(self, skeleton: Skeleton, up: NDArray[np.float64]) -> None:
        self.sk = skeleton
        self.names = skeleton.names
        self.words = [_split_name(n) for n in _without_common_prefix(skeleton.names)]  # (side, base) per joint
        self.parents = skeleton.parents
        self.pos = skeleton.rest_positions()
        self.children = [skeleton.children(j) for j in range(len(skeleton))]
        self.up = up
        self.tip = self.pos.copy()  # each joint's farthest own tip: its end site, or itself
        for j, off in skeleton.end_sites.items():
            self.tip[j] = self.pos[j] + off
        n = len(skeleton)
        self.reach = np.zeros(n)  # distance from a joint to the farthest tip of its subtree
        for j in range(n - 1, -1, -1):
            own = float(np.linalg.norm(self.tip[j] - self.pos[j]))
            kids = [self.reach[c] + float(np.linalg.norm(self.pos[c] - self.pos[j])) for c in self.children[j]]
            self.reach[j] = max([own, *kids])
        heights = np.concatenate([self.pos @ up, self.tip @ up])
        self.height = float(heights.max() - heights.min()) or 1.0
        self.floor = float(heights.min())

    def ancestors(self, j: int) -> list[int]:
        """``j`` and its ancestors, ``j`` first."""
        out = []
        while j >= 0:
            out.append(j)
            j = int(self.parents[j])
        return out

    def lca(self, *joints: int) -> int:
        common = set(self.ancestors(joints[0]))
        for j in joints[1:]:
            common &= set(self.ancestors(j))
        return max(common)  # parents come first, so the deepest common ancestor has the largest index

    def is_descendant(self, j: int, of: int) -> bool:
        return of in self.ancestors(j)

    def twist(self, j: int) -> bool:
        return _is_twist(self.words[j][1])

    def main_child(self, j: int) -> int | None:
        """The child carrying the chain on (largest reach), preferring bones not named twist/roll."""
        kids = self.children[j]
        if not kids:
            return None
        plain = [c for c in kids if not self.twist(c)] or kids
        return max(plain, key=lambda c: self.reach[c] + float(np.linalg.norm(self.pos[c] - self.pos[j])))

    def upper_of(self, j: int) -> int | None:
        p = int(self.parents[j])
        while p >= 0 and self.twist(p):
            p = int(self.parents[p])
        return p if p >= 0 else None

    def extremity_of(self, j: int) -> int | None:
        c = self.main_child(j)
        while c is not None and self.twist(c) and self.children[c]:
            c = self.main_child(c)
        return c

    def chain(self, start: int) -> list[int]:
        out = [start]
        while (c := self.main_child(out[-1])) is not None:
            out.append(c)
        return out

    def h(self, p: NDArray[np.float64]) -> float:
        return float(p @ self.up)


def _forward(tree: _Tree, feet: Sequence[int]) -> NDArray[np.float64]:
    """Facing direction from the feet (ankle → toe tip, horizontal); +Z when they give none."""
    v = np.zeros(3)
    for f in feet:
        below = [c for c in range(len(tree.names)) if tree.is_descendant(c, f)]
        far = max(below, key=lambda c: np.linalg.norm(tree.tip[c] - tree.pos[f]))
        v += tree.tip[far] - tree.pos[f]
    v -= (v @ tree.up) * tree.up
    n = np.linalg.norm(v)
    return v / n if n > 0.02 * tree.height else np.array([0.0, 0.0, 1.0])


def _middle_by_name(tree: _Tree) -> dict[tuple[str, str], int]:
    """(side, limb) → the limb's middle joint, where names say so unambiguously."""
    found: dict[tuple[str, str], list[int]] = {}
    for j, (side, base) in enumerate(tree.words):
        if side is None:
            continue
        for limb in ("arm", "leg"):
            if _is_middle(limb, base):
                found.setdefault((side, limb), []).append(j)
    # Several matches (e.g. "LeftKnee" and "LeftKneeEnd"): keep the one nearest the root.
    return {k: min(v, key=lambda j: len(tree.ancestors(j))) for k, v in found.items()}


def _middle_by_topology(tree: _Tree) -> dict[tuple[str, str], int]:
    """(side, limb) → middle joint from the branching structure and rest geometry alone."""
    extent = float(np.max(np.ptp(np.vstack([tree.pos, tree.tip]), axis=0)))
    if tree.height < 0.5 * extent:
        raise MappingError(f"the rest pose does not stand along {tree.up.tolist()} (its extent that way is "
                           f"{tree.height:.3g} of {extent:.3g}); topology needs a standing rest pose")
    leaves = [j for j in range(len(tree.names)) if not tree.children[j]]
    if len(leaves) < 5:
        raise MappingError(f"the skeleton has {len(leaves)} leaf joints; a full body needs at least 5 "
                           "(head, two hands, two feet)")
    by_height = sorted(leaves, key=lambda j: tree.h(tree.tip[j]))
    foot1 = by_height[0]
    foot2 = next((j for j in by_height[1:] if tree.h(tree.pos[tree.lca(foot1, j)]) - tree.floor
                  >= 0.35 * tree.height), None)
    head = by_height[-1]
    if foot2 is None or tree.lca(foot1, foot2, head) in (foot1, foot2, head):
        raise MappingError("cannot find two legs in the skeleton's rest pose (expected two leaf chains reaching "
                           "the floor from the hips, with +Y up)")
    pelvis = tree.lca(foot1, foot2, head)
    spine = [j for j in tree.ancestors(head) if tree.is_descendant(j, pelvis) and j != pelvis]
    branches = [c for s in spine for c in tree.children[s] if c not in spine]
    branches = [c for c in branches if tree.reach[c] >= 0.2 * tree.height]
    if len(branches) < 2:
        raise MappingError("cannot find two arms branching from the spine (pelvis→head path) of the skeleton")
    arms = sorted(branches, key=lambda c: -tree.reach[c])[:2]
    hips = tree.lca(foot1, foot2)  # the pelvis itself, or a joint below it carrying only the legs
    legs = [next(c for c in tree.children[hips] if tree.is_descendant(f, c)) for f in (foot1, foot2)]
    lateral = np.cross(tree.up, _forward(tree, [_leaf_parent_foot(tree, foot1), _leaf_parent_foot(tree, foot2)]))
    out: dict[tuple[str, str], int] = {}
    origin = tree.pos[pelvis]
    for limb, starts in (("arm", arms), ("leg", legs)):
        sides = []
        for s in starts:
            sub = [j for j in range(len(tree.names)) if tree.is_descendant(j, s)]
            sides.append(float(np.mean(tree.tip[sub] - origin, axis=0) @ lateral))
        if np.sign(sides[0]) == np.sign(sides[1]):
            raise MappingError(f"both {limb} chains lie on the same side of the body; cannot tell left from right")
        for s, lat in zip(starts, sides, strict=True):
            out[("L" if lat > 0 else "R", limb)] = _middle_of_chain(tree, tree.chain(s), limb)
    return out


def _leaf_parent_foot(tree: _Tree, leaf: int) -> int:
    """The ankle above a toe leaf: the middle-of-chain extremity is not known yet, so take the lowest joint whose
    parent sits clearly higher (the ankle is where the leg stops going down)."""
    j = leaf
    while tree.parents[j] >= 0 and tree.h(tree.pos[tree.parents[j]]) - tree.h(tree.pos[j]) < 0.1 * tree.height:
        j = int(tree.parents[j])
    return j


def _middle_of_chain(tree: _Tree, chain: list[int], limb: str) -> int:
    lengths = [float(np.linalg.norm(tree.pos[b] - tree.pos[a])) for a, b in itertools.pairwise(chain)]
    if len(lengths) < 2:
        raise MappingError(f"the {limb} chain starting at {tree.names[chain[0]]!r} is too short for three segments")
    # Upper and middle bones: two consecutive long bones followed by a short extremity (hand, foot). Scoring the
    # shorter long bone minus the extremity's reach rejects the clavicle + upper arm pair, whose "extremity"
    # would be the whole forearm and hand.
    k = max(range(len(lengths) - 1), key=lambda i: min(lengths[i], lengths[i + 1]) - tree.reach[chain[i + 2]])
    return chain[k + 1]


def suggest_layout(skeleton: Skeleton, up: Sequence[float] = (0.0, 1.0, 0.0)) -> dict[str, str]:
    """Role → joint name for all 15 :data:`ROLES`, by names where they are familiar, else by topology.

    Raises :class:`MappingError` naming what could not be found.
    """
    up_v = np.asarray(up, dtype=np.float64)
    tree = _Tree(skeleton, up_v / np.linalg.norm(up_v))
    by_preset = _layout_by_preset(tree)
    if by_preset is not None:
        return by_preset
    middles = _middle_by_name(tree)
    if len(middles) < 4:
        try:
            topo = _middle_by_topology(tree)
        except MappingError as exc:
            named = ", ".join(f"{s}{limb}" for s, limb in middles) or "none"
            raise MappingError(f"cannot suggest a full-body layout: joint names identify only {named} of the four "
                               f"limbs, and by topology: {exc}") from None
        middles = {**topo, **middles}
    roles: dict[str, int] = {}
    for side, word in (("L", "left"), ("R", "right")):
        for limb, names in (("arm", ("upper_arm", "forearm", "hand")), ("leg", ("thigh", "shin", "foot"))):
            mid = middles[(side, limb)]
            upper, extremity = tree.upper_of(mid), tree.extremity_of(mid)
            if upper is None or extremity is None:
                raise MappingError(f"the {word} {limb}'s middle joint {tree.names[mid]!r} has no "
                                   f"{'parent' if upper is None else 'child'} for the "
                                   f"{names[0] if upper is None else names[2]}")
            roles[f"{word}_{names[0]}"], roles[f"{word}_{names[1]}"], roles[f"{word}_{names[2]}"] = (
                upper, mid, extremity)
    roles["chest"] = tree.lca(roles["left_upper_arm"], roles["right_upper_arm"])
    roles["pelvis"] = tree.lca(roles["left_thigh"], roles["right_thigh"], roles["chest"])
    roles["head"] = _head(tree, roles["chest"])
    if roles["chest"] == roles["pelvis"] or not tree.is_descendant(roles["chest"], roles["pelvis"]):
        raise MappingError(f"the arms do not branch from a spine above the pelvis {tree.names[roles['pelvis']]!r}")
    used: dict[int, str] = {}
    for role in ROLES:
        j = roles[role]
        if j in used:
            raise MappingError(f"joint {tree.names[j]!r} would serve both {used[j]} and {role}")
        used[j] = role
    return {r: tree.names[roles[r]] for r in ROLES}


def _layout_by_preset(tree: _Tree) -> dict[str, str] | None:
    """The layout from a naming preset (:mod:`orient2_core.body.presets`) that names every role but the chest
    (the joint where the arms meet) with a consistent tree, else None. Rigify's metarig has its head on
    ``spine.006`` (the highest tip is the face), its generated rig the ``DEF-`` chain."""
    _, found = presets.best_preset(tree.sk)
    if not set(ROLES) - {"chest"} <= set(found):
        return None
    roles = {r: found[r] for r in ROLES if r != "chest"}
    roles["chest"] = tree.lca(roles["left_upper_arm"], roles["right_upper_arm"])
    chains = [("pelvis", "chest"), ("chest", "head"), *((f"{s}_{a}", f"{s}_{b}") for s in ("left", "right")
              for a, b in (("upper_arm", "forearm"), ("forearm", "hand"), ("thigh", "shin"), ("shin", "foot")))]
    if len(set(roles.values())) != len(ROLES) or not all(
            tree.is_descendant(roles[b], roles[a]) for a, b in chains):
        return None
    return {r: tree.names[roles[r]] for r in ROLES}


def _head(tree: _Tree, chest: int) -> int:
    """The head: a joint named Head above the chest, else the last bone with length (≥ 3 % of the height) on the
    chest→top path (a zero-length head end site puts it on the bone below)."""
    above = [j for j in range(len(tree.names)) if tree.is_descendant(j, chest) and j != chest]
    named = [j for j in above if tree.words[j] == (None, "head")]
    if named:
        return min(named, key=lambda j: len(tree.ancestors(j)))
    if not above:
        raise MappingError(f"nothing above the chest joint {tree.names[chest]!r} to carry the head device")
    top = max(above, key=lambda j: tree.h(tree.tip[j]))
    path = [j for j in tree.ancestors(top) if j in above]  # top first
    ends = [tree.tip[top], *(tree.pos[j] for j in path[:-1])]
    for j, end in zip(path, ends, strict=True):
        if np.linalg.norm(end - tree.pos[j]) >= 0.03 * tree.height:
            return j
    raise MappingError(f"cannot find a head bone above the chest joint {tree.names[chest]!r}")
