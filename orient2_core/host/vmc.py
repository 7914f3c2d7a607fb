"""The VMC protocol (OSC over UDP, Unity humanoid bones): VMC out as a frame plugin, VMC in as a capture source.

What the protocol says and what receivers parse is written down, with sources, in ``docs/vmc.md``. In short:
one OSC bundle per frame holding ``/VMC/Ext/OK 1``, ``/VMC/Ext/T time``, ``/VMC/Ext/Root/Pos "root" p q`` and
``/VMC/Ext/Bone/Pos name p q`` per bone (``p`` 3 float32, ``q`` 4 float32 x y z w), Unity's left-handed Y-up
axes, metres. A bone's pose is **local to its parent bone** in Unity's humanoid hierarchy (:data:`HUMANOID_PARENT`)
of a model whose bones rest with identity rotation (a normalised VRM); the root's pose is absolute, receivers
treat it as local (to the scene).

**VMC out** (:class:`VmcSender`, a :class:`~orient2_core.host.plugins.FramePlugin`): the humanoid bones of the
skeleton are found by the mapping's role detection (:func:`humanoid_bones`); each bone's local rotation is the
rotation from its nearest humanoid ancestor's world rotation to its own (joints in between are folded in), its
local position the current offset from that ancestor in the ancestor's frame; the Hips carry their rest position
and the root carries how far the hips moved from it (so a receiver that ignores bone positions keeps its avatar on
its own feet). Axes go through :func:`orient2_core.model.frames.unity_from_yup_quats`.

**VMC in** (:class:`VmcSource`, the same capture-source interface as :class:`~orient2_core.host.network.Network`):
every received bone becomes a "device" with id ``HumanBodyBones`` value + 1 (:data:`DEVICE_IDS`; Hips = 1), whose
orientation is the bone's world rotation made through the humanoid hierarchy exactly as the spec defines it
(root ⊗ Hips ⊗ Spine ⊗ ...; a bone not sent is absent from the sender's model, so it is skipped), converted to
Y-up and then NED like a device quaternion (:data:`~orient2_core.model.frames.NED_FROM_YUP`). Frames are
:class:`VmcFrame` (a :class:`~orient2_core.host.network.Frame` with the hips' world position added): one per
bundle, on a capture clock that follows the sender's ``/VMC/Ext/T`` (re-anchored to arrival time when that clock
jumps or is absent), a gap of missing bundles delivered as lost frames like a lost radio frame. Malformed or
hostile datagrams are counted (:attr:`VmcSource.counters`) and dropped; nothing a sender does raises here.
"""

from __future__ import annotations

import contextlib
import math
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pythonosc import osc_bundle_builder, osc_message, osc_message_builder

from orient2_core.body.mapping import ROLES, Mapping, suggest_layout
from orient2_core.errors import LinkError, MappingError
from orient2_core.host.network import DeviceInfo, DeviceStatus, Frame, LinkStats, PowerEvent, QueuedSource, _Capture
from orient2_core.host.plugins import PosedFrame
from orient2_core.model import frames as axes
from orient2_core.model import quat
from orient2_core.model.skeleton import Skeleton, guess_meters_per_unit

__all__ = [
    "CORE_BONES",
    "DEFAULT_PORT",
    "DEVICE_IDS",
    "HUMANOID_PARENT",
    "HUMAN_BODY_BONES",
    "VmcFrame",
    "VmcSender",
    "VmcSource",
    "decode_datagram",
    "encode_frame",
    "humanoid_bones",
    "meters_per_unit",
    "parse_host_port",
    "vmc_mapping",
    "vmc_plugins",
]

#: Marionettes (receivers) listen here by default (the spec's "commonly port 39539").
DEFAULT_PORT = 39539

_SIDES = ("Left", "Right")
_FINGERS = tuple(f"{s}{f}{k}" for s in _SIDES for f in ("Thumb", "Index", "Middle", "Ring", "Little")
                 for k in ("Proximal", "Intermediate", "Distal"))
#: Unity's ``HumanBodyBones`` enum in value order (0 = Hips ... 54 = UpperChest; LastBone = 55 is not a bone).
HUMAN_BODY_BONES: tuple[str, ...] = (
    "Hips", "LeftUpperLeg", "RightUpperLeg", "LeftLowerLeg", "RightLowerLeg", "LeftFoot", "RightFoot",
    "Spine", "Chest", "Neck", "Head", "LeftShoulder", "RightShoulder", "LeftUpperArm", "RightUpperArm",
    "LeftLowerArm", "RightLowerArm", "LeftHand", "RightHand", "LeftToes", "RightToes", "LeftEye", "RightEye",
    "Jaw", *_FINGERS, "UpperChest",
)  # fmt: skip
#: The take's device id of each bone: its ``HumanBodyBones`` value + 1 (ids are positive; stable across senders).
DEVICE_IDS: dict[str, int] = {name: i + 1 for i, name in enumerate(HUMAN_BODY_BONES)}
_BONE_OF_ID = {i: name for name, i in DEVICE_IDS.items()}

#: Each bone's parent in Unity's humanoid hierarchy (None for Hips, whose parent is the model root).
HUMANOID_PARENT: dict[str, str | None] = {"Hips": None, "Spine": "Hips", "Chest": "Spine", "UpperChest": "Chest",
                                          "Neck": "UpperChest", "Head": "Neck", "LeftEye": "Head",
                                          "RightEye": "Head", "Jaw": "Head"}
for _s in _SIDES:
    HUMANOID_PARENT.update({f"{_s}Shoulder": "UpperChest", f"{_s}UpperArm": f"{_s}Shoulder",
                            f"{_s}LowerArm": f"{_s}UpperArm", f"{_s}Hand": f"{_s}LowerArm",
                            f"{_s}UpperLeg": "Hips", f"{_s}LowerLeg": f"{_s}UpperLeg", f"{_s}Foot": f"{_s}LowerLeg",
                            f"{_s}Toes": f"{_s}Foot"})
    for _f in ("Thumb", "Index", "Middle", "Ring", "Little"):
        HUMANOID_PARENT.update({f"{_s}{_f}Proximal": f"{_s}Hand", f"{_s}{_f}Intermediate": f"{_s}{_f}Proximal",
                                f"{_s}{_f}Distal": f"{_s}{_f}Intermediate"})
#: The bones every VMC out bundle carries for a full-body skeleton (the acceptance set of issue 13).
CORE_BONES: tuple[str, ...] = ("Hips", "Spine", "Chest", "Neck", "Head", "LeftUpperArm", "RightUpperArm",
                               "LeftLowerArm", "RightLowerArm", "LeftUpperLeg", "RightUpperLeg", "LeftLowerLeg",
                               "RightLowerLeg", "LeftFoot", "RightFoot")

#: Mapping role → Unity bone (the roles :func:`orient2_core.body.mapping.suggest_layout` finds).
_ROLE_BONE = {"pelvis": "Hips", "chest": "Chest", "head": "Head"}
for _s in _SIDES:
    _w = _s.lower()
    _ROLE_BONE.update({f"{_w}_upper_arm": f"{_s}UpperArm", f"{_w}_forearm": f"{_s}LowerArm", f"{_w}_hand": f"{_s}Hand",
                       f"{_w}_thigh": f"{_s}UpperLeg", f"{_w}_shin": f"{_s}LowerLeg", f"{_w}_foot": f"{_s}Foot"})
_BONE_ROLE = {b: r for r, b in _ROLE_BONE.items()}
assert set(_ROLE_BONE) == set(ROLES)


def _depth(bone: str) -> int:
    n, p = 0, HUMANOID_PARENT[bone]
    while p is not None:
        n, p = n + 1, HUMANOID_PARENT[p]
    return n


#: Parents before children: the order bones are composed (and sent) in.
_HIERARCHY_ORDER = tuple(sorted(HUMAN_BODY_BONES, key=lambda b: (_depth(b), HUMAN_BODY_BONES.index(b))))


def _between(skeleton: Skeleton, top: int, bottom: int) -> list[int]:
    """Joints strictly between ancestor ``top`` and ``bottom``, nearest ``top`` first."""
    chain = skeleton.ancestors(bottom)
    if top not in chain:
        return []
    return list(reversed(chain[1:chain.index(top)]))


def humanoid_bones(skeleton: Skeleton) -> dict[str, int]:
    """Unity bone name → joint index, from the mapping's role detection (names, else topology).

    The 15 roles give Hips, Chest, Head, the arms, hands, legs and feet. The rest follow from the tree: Spine is
    the first joint above the pelvis on the way to the chest (the chest itself becomes Spine, and Chest is left
    out, when nothing lies between), Neck the first joint above the chest on the way to the head, a Shoulder the
    joint just above an upper arm when it lies below the chest, Toes a foot's first child. Raises
    :class:`MappingError` for a skeleton that is not a full body."""
    layout = suggest_layout(skeleton)
    idx = {r: skeleton.index(n) for r, n in layout.items()}
    bones = {_ROLE_BONE[r]: j for r, j in idx.items()}
    spine = _between(skeleton, idx["pelvis"], idx["chest"])
    if spine:
        bones["Spine"] = spine[0]
    else:
        bones["Spine"] = bones.pop("Chest")
    chest = idx["chest"]
    neck = _between(skeleton, chest, idx["head"])
    if neck:
        bones["Neck"] = neck[0]
    for s in _SIDES:
        above = _between(skeleton, chest, bones[f"{s}UpperArm"])
        if above:
            bones[f"{s}Shoulder"] = above[-1]
        toes = skeleton.children(bones[f"{s}Foot"])
        if toes:
            bones[f"{s}Toes"] = toes[0]
    return bones


def vmc_mapping(skeleton: Skeleton, device_ids: Iterable[int] | None = None) -> Mapping:
    """The mapping of a VMC take onto ``skeleton``: each bone's device (:data:`DEVICE_IDS`) on the joint that
    bone is (:func:`humanoid_bones`), with the layout role where the bone has one; only ``device_ids`` (e.g. the
    bones a sender was heard sending) when given."""
    bones = humanoid_bones(skeleton)
    heard = None if device_ids is None else set(device_ids)
    joints, roles = {}, {}
    for bone, j in bones.items():
        d = DEVICE_IDS[bone]
        if heard is not None and d not in heard:
            continue
        joints[d] = skeleton.names[j]
        if bone in _BONE_ROLE:
            roles[d] = _BONE_ROLE[bone]
    if not joints:
        raise MappingError(f"none of the bones heard ({sorted(heard or ())}) is a bone of this skeleton")
    return Mapping(joints, roles)


# --------------------------------------------------------------------------------------------------- VMC out


def _message(address: str, args: Sequence[object]) -> osc_message_builder.OscMessage:
    builder = osc_message_builder.OscMessageBuilder(address)
    for a in args:
        builder.add_arg(a, osc_message_builder.OscMessageBuilder.ARG_TYPE_FLOAT if isinstance(a, float) else None)
    return builder.build()


#: ``a ⊗ b = _HAMILTON @ (a_m b_n)``: the Hamilton product as a (4, 16) matrix of the products (index 4 m + n)
_HAMILTON = quat.multiply(np.eye(4)[:, None], np.eye(4)[None]).reshape(16, 4).T


def _rotation_quadratic() -> NDArray[np.float64]:
    """``to_matrix(a) - I`` is quadratic in ``a``: its (3, 3, 16) coefficients, one per product ``a_m a_n``."""
    out = np.zeros((3, 3, 16))
    e, eye3 = np.eye(4), np.eye(3)
    for m in range(4):
        out[:, :, 5 * m] = quat.to_matrix(e[m]) - eye3
        for n in range(m + 1, 4):
            out[:, :, 4 * m + n] = quat.to_matrix(e[m] + e[n]) - quat.to_matrix(e[m]) - quat.to_matrix(e[n]) + eye3
    return out


_ROTATION = _rotation_quadratic()
#: Y-up → Unity (:mod:`orient2_core.model.frames`): the positions' signs, and the rotation (w x y z) → as sent
#: (x y z w, Unity axes) as a matrix
_POSITION_SIGNS = axes.UNITY_FROM_YUP_MATRIX.diagonal().copy()
_WIRE_QUAT = (np.eye(4) * axes.unity_from_yup_quats(np.ones(4)))[[1, 2, 3, 0]]


class _SendPlan:
    """What is constant for one skeleton: the bones sent, each one's joint chain from its humanoid parent (padded
    with an identity joint to one length), and the bundle's bytes around the float values (laid out once by
    python-osc, filled in per frame). Not for two threads at once: it keeps its output buffer."""

    def __init__(self, skeleton: Skeleton) -> None:
        self.skeleton = skeleton
        bones = humanoid_bones(skeleton)
        self.names = [b for b in _HIERARCHY_ORDER if b in bones]
        n = len(skeleton)
        chains = []
        for b in self.names:
            p = HUMANOID_PARENT[b]
            while p is not None and p not in bones:
                p = HUMANOID_PARENT[p]
            j = bones[b]
            # the joints whose rotations lie between the parent bone's frame and this bone's; the Hips' chain
            # starts at the skeleton's root, whose offset is the frame's root position
            chains.append([*_between(skeleton, bones[p], j), j] if p is not None else skeleton.ancestors(j)[::-1])
        self.chain = np.full((len(chains), max(len(c) for c in chains)), n, dtype=np.int64)  # n: identity, 0
        for k, c in enumerate(chains):
            self.chain[k, :len(c)] = c
        self.hips = self.names.index("Hips")
        self.rest_hips = skeleton.rest_positions()[bones["Hips"]]
        self._offsets = np.vstack([skeleton.offsets, np.zeros(3)])
        # what a frame's values are products of, flat: its joint rotations, the identity (joint n), its root position
        self._source = np.concatenate([quat.identity((n + 1,)).reshape(-1), np.zeros(3)])
        self._source_q = self._source[:4 * n].reshape(n, 4)  # views: where a frame's numbers go
        self._source_root = self._source[4 * n + 4:]
        self._steps: list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]] = []
        self._steps_mpu: float | None = None
        # the bundle laid out by python-osc once; per frame only the float32 values (each message's tail) change
        ok = _message("/VMC/Ext/OK", [1])
        t = _message("/VMC/Ext/T", [0.0])
        poses = [_message("/VMC/Ext/Root/Pos", ["root", *[0.0] * 7])]
        poses += [_message("/VMC/Ext/Bone/Pos", [b, *[0.0] * 7]) for b in self.names]
        builder = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
        for m in (ok, t, *poses):
            builder.add_content(m)
        template = builder.build().dgram
        head = template[:16] + _sized(ok.dgram) + _sized(t.dgram)[:-4]
        prefixes = [_sized(m.dgram)[:-28] for m in poses]
        if len(template) != len(head) + 4 + sum(len(p) + 28 for p in prefixes):
            raise AssertionError("python-osc's bundle layout is not the one assumed here")
        starts = [len(head)]  # where each run of float32 values begins: T, then 7 per pose message
        at = len(head) + 4
        for prefix in prefixes:
            starts.append(at + len(prefix))
            at += len(prefix) + 28
        sizes = [4] + [28] * len(prefixes)
        self._value_bytes = np.concatenate([np.arange(s0, s0 + k) for s0, k in zip(starts, sizes, strict=True)])
        self._buffer = np.frombuffer(template, np.uint8).copy()
        self._values = np.empty(1 + 7 * len(prefixes))  # T, then root and bones: p (3), q (x y z w)
        self._poses = self._values[1:].reshape(-1, 7, 1)  # a view the last step's products are written into
        self._float32 = np.empty(len(self._values), ">f4")  # the values as sent, and their bytes (a view)
        self._float32_bytes = self._float32.view(np.uint8)

    def _fold_steps(self, mpu: float) -> list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]]:
        """The frame's values as products of pairs of numbers, summed by a matrix per step of the chain fold.

        Rows: the root's message, then each bone's. Step ``k`` takes a row's rotation so far ``a`` (its chain's
        first joint's at step 1) to ``a ⊗ q[chain k]`` and adds ``R(a) v`` to its position (``v`` the joint's
        offset, fixed): ``R(a) v = v + Σ (_ROTATION v)[., mn] a_m a_n``. Per row 36 products: ``a_m a_n`` (16),
        ``a_m q_n`` (16), the root position × 1 (3) and 1 × 1 (the fixed offsets). (left, right) are their
        factors' flat indices into :attr:`_source` (step 1) or the previous step's rows (R × 4, w x y z) then
        :attr:`_source`; the (R, 7, 36) matrix gives positions in Unity axes and metres and, at the last step, the
        rotations as sent (x y z w, Unity axes). The Hips sit at their rest place on the root, which carries how
        far they moved from it and no rotation. Joints padded with the identity (offset 0) change nothing."""
        n_rot = len(self._source) - 3  # 4 (J + 1)
        one, root_at = n_rot - 4, n_rot  # the identity's w; the root position
        chain = self.chain if self.chain.shape[1] > 1 else np.hstack([self.chain, np.full((len(self.chain), 1),
                                                                                          one // 4)])
        chain = np.vstack([chain[self.hips], chain])  # the root's row follows the Hips' chain
        rows, n_steps = len(chain), chain.shape[1] - 1
        unity = _POSITION_SIGNS * mpu
        m, n = np.arange(4).repeat(4), np.tile(np.arange(4), 4)
        fixed = self._offsets[chain[:, 1:]].sum(axis=1) + np.where(chain[:, :1] == 0, 0.0, self._offsets[chain[:, 0]])
        fixed[0] -= self.rest_hips  # the root: how far the Hips moved from their rest place
        steps = []
        for k in range(1, n_steps + 1):
            shift = 0 if k == 1 else 4 * rows
            acc = chain[:, :1] * 4 if k == 1 else np.arange(rows)[:, None] * 4
            joint = shift + chain[:, k:k + 1] * 4
            left = np.hstack([acc + m, acc + m, np.full((rows, 3), shift + one), np.full((rows, 1), shift + one)])
            right = np.hstack([acc + n, joint + n, shift + root_at + np.arange(3)[None].repeat(rows, 0),
                               np.full((rows, 1), shift + one)])
            matrix = np.zeros((rows, 7, 36))
            matrix[:, :3, :16] = np.einsum("ijk,bj->bik", _ROTATION, self._offsets[chain[:, k]]) * unity[:, None]
            matrix[:, 3:, 16:32] = _WIRE_QUAT @ _HAMILTON if k == n_steps else _HAMILTON
            if k == 1:
                matrix[chain[:, 0] == 0, :3, 32:35] = np.diag(unity)
                matrix[:, :3, 35] = fixed * unity
            matrix[1 + self.hips, :3] = 0.0  # the Hips' position: their rest place
            if k == 1:
                matrix[1 + self.hips, :3, 35] = self.rest_hips * unity
            if k == n_steps:
                matrix[0, 3:] = 0.0
                matrix[0, 6, 35] = 1.0  # the root's rotation: none (w = 1)
            steps.append((left.reshape(-1), right.reshape(-1), matrix))
        return steps

    def values(self, frame: PosedFrame) -> NDArray[np.float64]:
        """The bundle's float values (float64, before the float32 rounding): T, then the root's and each bone's
        ``px py pz qx qy qz qw`` relative to its humanoid parent (the Hips': world), folding in the joints in
        between, in Unity axes and metres (kept by the plan: copy to keep them)."""
        mpu = float(frame.meters_per_unit)
        if mpu != self._steps_mpu:
            self._steps, self._steps_mpu = self._fold_steps(mpu), mpu
        base = self._source
        self._source_q[...] = frame.local_q
        self._source_root[...] = frame.root_pos
        poses, source, moved = self._poses, base, None
        for k, (left, right, matrix) in enumerate(self._steps):
            products = (source[left] * source[right]).reshape(len(matrix), 36, 1)
            if k + 1 == len(self._steps):
                np.matmul(matrix, products, out=poses)
            else:  # a longer chain: the rotations so far feed the next step, the positions add up
                out = np.matmul(matrix, products)[..., 0]
                moved = out[:, :3] if moved is None else moved + out[:, :3]
                source = np.concatenate([out[:, 3:].reshape(-1), base])
        values = self._values
        values[0] = frame.time_s
        pose = poses[..., 0]
        if moved is not None:
            pose[:, :3] += moved
        rot = pose[:, 3:]
        norm2 = np.einsum("ij,ij->i", rot, rot)
        if np.minimum.reduce(norm2) > 0:
            np.divide(rot, np.sqrt(norm2)[:, None], out=rot)
        else:  # nothing a rotation can be made of (NaN, zeros): quat.normalize's identity
            rot[:] = quat.normalize(rot[:, [3, 0, 1, 2]])[:, [1, 2, 3, 0]]
        return values

    def encode(self, frame: PosedFrame) -> bytes:
        """The bundle of ``frame``: the template with the float32 values (big-endian) written in."""
        self._float32[...] = self.values(frame)
        self._buffer[self._value_bytes] = self._float32_bytes
        return self._buffer.tobytes()


def _sized(dgram: bytes) -> bytes:
    """A bundle element: its size (int32, big-endian) then its bytes."""
    return len(dgram).to_bytes(4, "big") + dgram


def encode_frame(frame: PosedFrame, plan: _SendPlan | None = None) -> bytes:
    """One VMC bundle (bytes) for ``frame``: OK, T, Root/Pos, then Bone/Pos per humanoid bone, parents first."""
    return (plan or _SendPlan(frame.skeleton)).encode(frame)


def meters_per_unit(skeleton: Skeleton, given: float | None = None) -> float:
    """``given`` (checked), else the skeleton's unit as the USD export chooses it
    (:func:`~orient2_core.model.skeleton.guess_meters_per_unit`, ``docs/units.md``)."""
    if given is not None:
        if not given > 0:
            raise MappingError(f"--meters-per-unit must be positive, got {given}")
        return float(given)
    return guess_meters_per_unit(skeleton)[0]


def parse_host_port(text: str, default_host: str = "127.0.0.1", *, allow_zero: bool = False) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``vmc://HOST:PORT`` → (host, port); a :class:`LinkError` in one line
    (``allow_zero``: port 0, "any free port", for a listener)."""
    s = text.strip()
    if s.startswith("vmc://"):
        s = s[len("vmc://"):]
    s = s.rstrip("/")
    host, sep, port_s = s.rpartition(":")
    if not sep:
        host, port_s = "", s
    host = host.strip("[]") or default_host
    try:
        port = int(port_s)
    except ValueError:
        raise LinkError(f"not HOST:PORT: {text!r}") from None
    if not (0 if allow_zero else 1) <= port < 65536:
        raise LinkError(f"port out of range in {text!r}")
    return host, port


class VmcSender:
    """VMC out: sends one bundle per posed frame to ``host:port`` over UDP (a plugin: run it by a
    :class:`~orient2_core.host.plugins.PluginRunner`). A receiver that is not there costs nothing but the send;
    ``sent`` counts bundles handed to the socket, ``send_errors`` those the OS refused (e.g. ICMP port
    unreachable reported on a later send, a full send buffer). ``inline``: the socket never blocks and a bundle is
    made in tens of microseconds, so the runner sends it from the capture's thread, with no hand-off."""

    inline = True

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> None:
        self.address = (host, int(port))
        self.name = f"vmc:{host}:{port}"
        try:
            infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise LinkError(f"cannot resolve VMC receiver {host}:{port}: {exc}") from None
        family, _, _, _, self._sockaddr = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._plan: _SendPlan | None = None
        self.sent = 0
        self.send_errors = 0
        self.last_sent_host_s: float | None = None

    def handle(self, frame: PosedFrame) -> None:
        if self._plan is None or self._plan.skeleton is not frame.skeleton:
            self._plan = _SendPlan(frame.skeleton)
        data = encode_frame(frame, self._plan)
        try:
            self._sock.sendto(data, self._sockaddr)
            self.sent += 1
            self.last_sent_host_s = time.monotonic()
        except OSError:  # nobody listening (ICMP refused), buffer full: a dropped bundle, never a failed capture
            self.send_errors += 1

    def close(self) -> None:
        self._sock.close()


def vmc_plugins(targets: Iterable[str] | None) -> list[VmcSender]:
    """One :class:`VmcSender` per ``HOST:PORT`` (the CLI's repeatable ``--vmc``)."""
    return [VmcSender(*parse_host_port(t)) for t in targets or ()]


# ---------------------------------------------------------------------------------------------------- VMC in


@dataclass(frozen=True)
class VmcBones:
    """What one datagram said: bone name → (local position (3,) Unity metres, local rotation (4,) w x y z Unity),
    the root's pose (or None), the sender's time (or None), and how many messages were refused."""

    bones: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]
    root: tuple[NDArray[np.float64], NDArray[np.float64]] | None
    time_s: float | None
    bad_messages: int = 0
    unknown_bones: int = 0
    bundle: bool = True


def _pose_args(params: Sequence[object]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Position and unit quaternion (w, x, y, z) from ``name px py pz qx qy qz qw``; None when malformed."""
    if len(params) < 8 or not isinstance(params[0], str):
        return None
    vals = params[1:8]
    if not all(isinstance(v, (float, int)) and not isinstance(v, bool) for v in vals):
        return None
    v = np.array(vals, dtype=np.float64)
    if not np.all(np.isfinite(v)) or np.any(np.abs(v[:3]) > 1e4):
        return None
    q = np.array([v[6], v[3], v[4], v[5]])
    n = float(np.linalg.norm(q))
    if not 0.5 < n < 1.5:  # senders send unit quaternions in float32; anything far off is not a rotation
        return None
    return v[:3], q / n


_BUNDLE = b"#bundle\x00"
_MAX_DEPTH = 4


def _elements(data: bytes, depth: int = 0) -> list[bytes] | None:
    """The OSC messages of a packet (a message, or a bundle of sized elements, nested at most
    :data:`_MAX_DEPTH` deep); None when the framing is broken. OSC packets are 4-byte aligned, which rejects most
    garbage before any parsing."""
    if len(data) % 4 or not data:
        return None
    if data[:1] == b"/":
        return [data]
    if not data.startswith(_BUNDLE) or len(data) < 16 or depth >= _MAX_DEPTH:
        return None
    out: list[bytes] = []
    i = 16  # header and time tag
    while i < len(data):
        if i + 4 > len(data):
            return None
        size = int.from_bytes(data[i:i + 4], "big")
        i += 4
        if size <= 0 or size % 4 or i + size > len(data):
            return None
        inner = _elements(data[i:i + size], depth + 1)
        if inner is None:
            return None
        out += inner
        i += size
    return out


def decode_datagram(data: bytes) -> VmcBones | None:
    """Parse one UDP datagram (an OSC bundle or message); None when it is not OSC at all. Never raises."""
    data = bytes(data)
    elements = _elements(data)
    if elements is None:
        return None
    try:
        messages = [osc_message.OscMessage(e) for e in elements]
    except Exception:  # python-osc raises ParseError, but a hostile datagram may trip anything inside it
        return None
    bones: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    root = None
    time_s = None
    bad = unknown = 0
    for m in messages:
        address, params = m.address, m.params
        if not isinstance(address, str) or not isinstance(params, list):
            bad += 1
            continue
        if address == "/VMC/Ext/Bone/Pos":
            pose = _pose_args(params)
            if pose is None:
                bad += 1
            elif params[0] in DEVICE_IDS:
                bones[params[0]] = pose
            else:
                unknown += 1
        elif address == "/VMC/Ext/Root/Pos":
            pose = _pose_args(params)
            if pose is None:
                bad += 1
            else:
                root = pose
        elif address == "/VMC/Ext/T":
            if params and isinstance(params[0], (float, int)) and not isinstance(params[0], bool) \
                    and math.isfinite(params[0]):
                time_s = float(params[0])
            else:
                bad += 1
    return VmcBones(bones, root, time_s, bad, unknown, bundle=data[:8] == b"#bundle\x00")


_LEVELS_CACHE: dict[frozenset[str], tuple[list[str], list[tuple[NDArray[np.int64], NDArray[np.int64]]]]] = {}


def _levels(names: Iterable[str]) -> tuple[list[str], list[tuple[NDArray[np.int64], NDArray[np.int64]]]]:
    """The received bones in hierarchy order and, per depth, (bone indices, parent indices; -1: the root),
    each bone's parent being its nearest received ancestor (cached per set of bones)."""
    key = frozenset(names)
    hit = _LEVELS_CACHE.get(key)
    if hit is not None:
        return hit
    order = [b for b in _HIERARCHY_ORDER if b in key]
    at = {b: i for i, b in enumerate(order)}
    depth: dict[str, int] = {}
    by_depth: dict[int, list[tuple[int, int]]] = {}
    for b in order:
        p = HUMANOID_PARENT[b]
        while p is not None and p not in at:
            p = HUMANOID_PARENT[p]
        depth[b] = 0 if p is None else depth[p] + 1
        by_depth.setdefault(depth[b], []).append((at[b], -1 if p is None else at[p]))
    levels = [(np.array([i for i, _ in v]), np.array([p for _, p in v])) for _, v in sorted(by_depth.items())]
    if len(_LEVELS_CACHE) < 256:  # a hostile sender cycling through bone sets cannot grow it without bound
        _LEVELS_CACHE[key] = (order, levels)
    return order, levels


def world_from_locals(bones: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]],
                      root: tuple[NDArray[np.float64], NDArray[np.float64]] | None
                      ) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Each received bone's world (position, rotation) in Unity axes: composed root ⊗ ... ⊗ bone down the
    humanoid hierarchy, skipping bones the sender did not send (its model has none)."""
    if not bones:
        return {}
    order, levels = _levels(bones)
    n = len(order)
    lp = np.array([bones[b][0] for b in order])
    lq = np.array([bones[b][1] for b in order])
    wp = np.empty((n + 1, 3))
    wq = np.empty((n + 1, 4))
    wp[n], wq[n] = root if root is not None else (np.zeros(3), quat.identity())  # index -1: the root
    for idx, par in levels:
        base_q = wq[par]
        wp[idx] = wp[par] + np.einsum("bij,bj->bi", quat.to_matrix(base_q), lp[idx])
        wq[idx] = quat.multiply(base_q, lq[idx])
    return {b: (wp[i], wq[i]) for i, b in enumerate(order)}


@dataclass(frozen=True)
class VmcFrame(Frame):
    """A :class:`Frame` from a VMC sender, with the hips' world position (Y-up axes, metres; NaN when the
    Hips were not sent) — VMC carries the body's position, the radio does not."""

    root_pos_m: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))


class _VmcCapture(_Capture):
    """The radio's capture book-keeping (:class:`~orient2_core.host.network._Capture`: counters, loss, latency),
    with frames made from VMC bundles on a clock that follows the sender's."""

    def __init__(self, devices: tuple[int, ...], rate_hz: float) -> None:
        super().__init__(devices, rate_hz, 0.0)
        self.clock_sync_rtt_s = 0.0  # latency runs from a bundle's arrival on our own clock: nothing to sync
        self.names = [_BONE_OF_ID[d] for d in devices]
        self.offset_s: float | None = None  # capture clock = sender time + offset
        self.last_time_s: float | None = None
        self.intervals: deque[float] = deque(maxlen=64)
        self.behind_since_s: float | None = None  # arrival time since which bundles arrive over 1 s late

    def clock(self, sender_s: float | None, host_s: float) -> float:
        """The frame's time on the capture clock (0 at the start): the sender's clock while it runs steadily,
        re-anchored to arrival when it is absent, goes back, runs more than 1 s ahead of arrival, or stays more than
        1 s behind it for over 1 s. Bundles that merely arrive late (a sender or this reader held up on a loaded
        machine, the backlog then read at once) keep their times, so a stall is no loss."""
        arrival = host_s - self.started_host_s
        if sender_s is None:
            t = arrival
        else:
            late_s = None if self.offset_s is None else arrival - (sender_s + self.offset_s)
            if late_s is None or late_s <= 1.0:
                self.behind_since_s = None
            elif self.behind_since_s is None:
                self.behind_since_s = arrival
            if late_s is None or late_s < -1.0 or (
                    self.behind_since_s is not None and arrival - self.behind_since_s > 1.0) or (
                    self.last_time_s is not None and sender_s + self.offset_s <= self.last_time_s):
                self.offset_s = arrival - sender_s
                self.behind_since_s = None
            t = sender_s + self.offset_s
        if self.last_time_s is not None and t <= self.last_time_s:
            t = self.last_time_s + 1e-6
        return t

    def frames_from(self, parsed: VmcBones, host_s: float) -> list[VmcFrame]:
        t = self.clock(parsed.time_s, host_s)
        out: list[VmcFrame] = []
        if self.last_time_s is not None:
            dt = t - self.last_time_s
            period = float(np.median(self.intervals)) if len(self.intervals) >= 8 else 1.0 / self.rate_hz
            if period > 0 and dt > 1.5 * period:  # bundles that never arrived: lost frames, like lost radio frames
                n_lost = min(round(dt / period) - 1, 10_000)
                for k in range(n_lost):
                    out.append(self._lost_at(self.last_time_s + (k + 1) * dt / (n_lost + 1), host_s))
            else:
                self.intervals.append(dt)
        self.last_time_s = t
        world = world_from_locals(parsed.bones, parsed.root)
        d = len(self.devices)
        q = np.full((d, 4), np.nan)
        sample = np.full(d, np.nan)
        rows = [i for i, name in enumerate(self.names) if name in world]
        if rows:
            w = np.array([world[self.names[i]][1] for i in rows])
            q[rows] = quat.multiply(axes.NED_FROM_YUP, axes.unity_from_yup_quats(w))
            sample[rows] = t if parsed.time_s is None else parsed.time_s
        present = ~np.isnan(sample)
        hips = world.get("Hips")
        root_m = axes.unity_from_yup_vectors(hips[0]) if hips is not None else np.full(3, np.nan)
        with self.lock:
            self.heard += present
            self.received += 1
            number = self.next_number
            self.next_number = number + 1
        missing = tuple(a for a, p in zip(self.devices, present, strict=True) if not p)
        out.append(VmcFrame(number, host_s, t, self.devices, sample, q, missing, True, root_m))
        return out

    def _lost_at(self, t: float, host_s: float) -> VmcFrame:
        d = len(self.devices)
        with self.lock:
            number = self.next_number
            self.next_number += 1
        return VmcFrame(number, host_s, t, self.devices, np.full(d, np.nan), np.full((d, 4), np.nan), self.devices,
                        received=False)

    def record_out(self, frame: Frame, out_host_s: float) -> None:
        """Latency from the bundle's arrival (the sender's clock is not ours: no sample instant to start from)."""
        with self.lock:
            self.last_host_s = out_host_s
            if frame.received and frame.missing != self.devices:
                self.out_minus_frame_s.append(out_host_s - frame.host_time_s)  # host_offset_s stays 0

    def stats(self, counters: dict[str, int], sync_misses: dict[int, int] | None = None) -> LinkStats:
        with self.lock:
            intervals = list(self.intervals)
        stats = super().stats(counters, None)
        if intervals and np.median(intervals) > 0:
            stats.rate_hz = round(1.0 / float(np.median(intervals)), 3)  # the measured bundle rate
        return stats


class VmcSource(QueuedSource):
    """VMC in: a capture source listening for a VMC sender (a Performer such as SlimeVR Server, mocopi or a phone
    app) on UDP ``host:port``. The same interface as :class:`~orient2_core.host.network.Network` (discover, start,
    frames, queue, callbacks, stop, stats, close), so ``orient2 record``, ``stream`` and the add-on take it for a
    basestation. Each bone is a device (:data:`DEVICE_IDS`)."""

    def __init__(self, host: str = "0.0.0.0", port: int = DEFAULT_PORT, *, timeout_s: float = 2.0) -> None:
        self.url = f"vmc://{host}:{port}"
        self.timeout_s = timeout_s
        self.queue: queue.Queue[Frame] = queue.Queue()
        self.power_events: queue.Queue[PowerEvent] = queue.Queue()  # stays empty: VMC carries no battery reports
        self._callbacks: list[Callable[[Frame], None]] = []
        self.callback_error: Exception | None = None
        self.counters = {"datagrams": 0, "bundles": 0, "messages_alone": 0, "malformed_datagrams": 0,
                         "bad_messages": 0, "unknown_bones": 0, "without_bones": 0}
        self._heard: dict[str, int] = {}
        self._root: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._pending_time_s: float | None = None
        self._capture: _VmcCapture | None = None
        self._last: _VmcCapture | None = None
        self._error: LinkError | None = None
        self._closing = threading.Event()
        try:
            infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM, flags=socket.AI_PASSIVE)
            family, _, _, _, sockaddr = infos[0]
            self._sock = socket.socket(family, socket.SOCK_DGRAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self._sock.bind(sockaddr)
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot listen for VMC on {host}:{port}: {exc}") from None
        self._sock.settimeout(0.05)
        self.port = self._sock.getsockname()[1]
        self._reader = threading.Thread(target=self._read_loop, name="orient2-vmc-reader", daemon=True)
        self._reader.start()

    @classmethod
    def open(cls, url: str, *, timeout_s: float = 2.0) -> VmcSource:
        """``vmc://HOST:PORT`` (HOST the address to listen on: 0.0.0.0 for every interface; PORT 0 picks one)."""
        host, port = parse_host_port(url, default_host="0.0.0.0", allow_zero=True)
        return cls(host, port, timeout_s=timeout_s)

    def capture_left_s(self, device: int, status: DeviceStatus | None = None) -> float | None:
        """None: a VMC sender says nothing of its trackers' batteries."""
        return None

    def _read_loop(self) -> None:
        try:
            while not self._closing.is_set():
                try:
                    data = self._sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError as exc:
                    if not self._closing.is_set():
                        self._error = LinkError(f"VMC socket {self.url} failed: {exc}")
                    return
                self._dispatch(data, time.monotonic())
        except Exception as exc:  # a bug here must surface as a link failure, not as frames that stop coming
            self._error = LinkError(f"VMC reader for {self.url} failed: {exc!r}")
            raise

    def _dispatch(self, data: bytes, arrival_s: float) -> None:
        c = self.counters
        c["datagrams"] += 1
        parsed = decode_datagram(data)
        if parsed is None:
            c["malformed_datagrams"] += 1
            return
        c["bundles" if parsed.bundle else "messages_alone"] += 1
        c["bad_messages"] += parsed.bad_messages
        c["unknown_bones"] += parsed.unknown_bones
        # The reference sender (SampleBonesSendBundle.cs) sends Root/Pos, OK and T as lone messages around the
        # bones' bundle: the latest root pose holds until the next, a lone T dates the next bones.
        if parsed.root is not None:
            self._root = parsed.root
        if not parsed.bones:
            c["without_bones"] += 1
            if parsed.time_s is not None:
                self._pending_time_s = parsed.time_s
            return
        if parsed.root is None or parsed.time_s is None:
            parsed = VmcBones(parsed.bones, parsed.root or self._root,
                              parsed.time_s if parsed.time_s is not None else self._pending_time_s,
                              parsed.bad_messages, parsed.unknown_bones, parsed.bundle)
        self._pending_time_s = None
        for name in parsed.bones:
            self._heard[name] = self._heard.get(name, 0) + 1
        capture = self._capture
        if capture is None:
            return
        for frame in capture.frames_from(parsed, arrival_s):
            self._hand_out(frame, capture)

    # ------------------------------------------------------------------------------- the capture-source API

    def discover(self, window_ms: int = 200) -> list[DeviceInfo]:
        """The bones heard within ``window_ms`` (or before), as devices (address = :data:`DEVICE_IDS`)."""
        self._check()
        deadline = time.monotonic() + max(window_ms, 0) / 1e3
        wait_until = deadline + self.timeout_s
        while time.monotonic() < deadline or (not self._heard and time.monotonic() < wait_until):
            time.sleep(0.01)
        return [DeviceInfo(DEVICE_IDS[b], 0, 0) for b in sorted(self._heard, key=DEVICE_IDS.__getitem__)]

    def status(self, device: int) -> None:
        raise LinkError("a VMC sender has no device status")

    def start(self, devices: Iterable[int], rate_hz: float = 64.0, slot_us: int = 0) -> None:
        """Deliver frames of the bones ``devices`` from now on; ``rate_hz`` is the sender's nominal rate (gaps
        are judged against the measured bundle interval once a few have arrived)."""
        devices = tuple(int(d) for d in devices)
        if not devices or len(set(devices)) != len(devices):
            raise ValueError(f"a capture needs distinct device ids, got {devices}")
        unknown = [d for d in devices if d not in _BONE_OF_ID]
        if unknown:
            raise LinkError(f"device id(s) {unknown} are no VMC bone (ids are HumanBodyBones + 1, 1..55)")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if self._capture is not None:
            raise LinkError("a capture is already running; stop it first")
        self._check()
        self._capture = _VmcCapture(devices, float(rate_hz))

    @property
    def capturing(self) -> bool:
        return self._capture is not None

    def stop(self, *, read_status: bool = True) -> LinkStats:
        capture = self._capture
        self._capture = None
        self._last = capture or self._last
        return self.stats()

    def stats(self) -> LinkStats:
        capture = self._capture or self._last
        if capture is None:
            return LinkStats(serial=dict(self.counters))
        return capture.stats(dict(self.counters))

    _closed_text = "VMC source is closed"

    def _idle_text(self, wait_s: float) -> str:
        return f"no VMC bundle on {self.url} for {wait_s:g} s (the sender stopped?)"

    def close(self) -> None:
        if self._closing.is_set():
            return
        self._closing.set()
        self._reader.join(timeout=2.0)
        with contextlib.suppress(OSError):
            self._sock.close()
