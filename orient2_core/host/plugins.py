"""Frame plugins: what the host hands every posed frame to (the paper's per-frame "plugins": live view, export,
positioning). VMC out and the live line log are plugins; the capture engine drives them.

A plugin is anything with ``handle(frame)`` and ``close()`` (:class:`FramePlugin`). Plugins never block a
capture: :class:`PluginRunner` hands frames to each on a thread of its own through a small bounded queue, so a
slow or stopped receiver drops frames (counted per plugin in :attr:`PluginRunner.dropped`) while the take keeps
them all. A plugin whose ``handle`` cannot block and costs a fraction of a millisecond may say ``inline = True``
(VMC out: a non-blocking UDP send); the runner then calls it on the capture's thread, which saves the hand-off to
another thread (the interpreter lock's turn, milliseconds at the 99th percentile), with the same error rule.
A plugin that raises is reported once and switched off; the capture goes on.

:class:`LineLog` is the simplest plugin: one JSON object per posed frame and line (time, joint names once in the
first line, local rotations, root position, held joints), to a file or a stream (``-`` is stdout), flushed per
line so another program can follow it live (``tail -f``). It is a log like the take journal, appended as it goes,
not a file replaced atomically at the end.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from orient2_core.errors import OutputError
from orient2_core.files import check_overwrite
from orient2_core.model.skeleton import Skeleton

__all__ = ["FramePlugin", "LineLog", "PluginRunner", "PosedFrame"]


@dataclass(frozen=True)
class PosedFrame:
    """One posed frame.

    ``time_s`` is the capture clock (the take's), ``host_time_s`` the host's ``time.monotonic()`` when the frame's
    bytes arrived; ``local_q`` (J, 4) the joints' local rotations (w, x, y, z) of ``skeleton`` (its axes: BVH Y-up),
    ``root_pos`` (3,) the root joint's position in skeleton units (the stance root where nothing moves it);
    ``held`` (J,) True where a joint's device sample was missing and held; ``meters_per_unit`` the skeleton's unit;
    ``flags`` say what the frame is part of (``"stance"``, ``"recording"``, ``"live"``).
    """

    time_s: float
    host_time_s: float
    skeleton: Skeleton
    local_q: NDArray[np.float64]
    root_pos: NDArray[np.float64]
    held: NDArray[np.bool_]
    meters_per_unit: float = 0.01
    flags: frozenset[str] = field(default_factory=frozenset)


class FramePlugin(Protocol):
    """Receives posed frames on the runner's thread; ``close`` is called once when the capture ends."""

    name: str
    # inline (optional, default False): handle never blocks and is cheap, so the runner may call it on the capture's
    # thread (see the module docstring)

    def handle(self, frame: PosedFrame) -> None: ...

    def close(self) -> None: ...


class _Handler:
    """What both ways of running a plugin share: count what it handled; its first exception switches it off (kept
    in :attr:`error`) and never reaches the capture."""

    def __init__(self, plugin: FramePlugin) -> None:
        self.plugin = plugin
        self.handled = 0
        self.error: str | None = None

    def _handle(self, item: PosedFrame) -> None:
        if self.error is not None:
            return
        try:
            self.plugin.handle(item)
            self.handled += 1
        except Exception as exc:  # a plugin's failure must never reach the capture
            self.error = f"{type(exc).__name__}: {exc}"

    def _close_plugin(self) -> None:
        try:
            self.plugin.close()
        except Exception as exc:
            self.error = self.error or f"{type(exc).__name__}: {exc}"


class _Worker(_Handler):
    """One plugin on its own thread behind its own bounded queue (a slow plugin never delays another).

    The queue is a ``deque`` whose ``maxlen`` drops the oldest frame, and the thread sleeps on a bare lock the
    submitter releases: handing a frame over is an append and a release, with none of ``queue.Queue``'s
    Python-level locking on the capture's path or on the plugin's way to its frame."""

    def __init__(self, plugin: FramePlugin, max_queued: int) -> None:
        super().__init__(plugin)
        self._items: deque[object] = deque(maxlen=max(1, int(max_queued)))
        self._put = 0  # frames submitted (the submitter's count) and taken (the thread's): the rest were dropped
        self._taken = 0
        self._wake = threading.Lock()
        self._wake.acquire()  # locked: nothing to do; the submitter releases it when it adds something
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=f"orient2-plugin-{plugin.name}", daemon=True)
        self._thread.start()

    @property
    def dropped(self) -> int:
        return max(0, self._put - self._taken - len(self._items))

    def put(self, item: object) -> None:
        """Queue ``item`` without waiting; a full queue drops its oldest frame to make room."""
        self._items.append(item)
        self._put += 1
        self._signal()

    def _signal(self) -> None:
        if self._wake.locked():
            with contextlib.suppress(RuntimeError):  # released meanwhile: the thread is awake anyway
                self._wake.release()

    def _run(self) -> None:
        items = self._items
        while True:
            self._wake.acquire()
            while items:
                item = items.popleft()
                self._taken += 1
                self._handle(item)  # type: ignore[arg-type]
            if self._closing:
                return

    def close(self, timeout_s: float) -> None:
        """Hand over what is queued, stop the thread (waiting at most ``timeout_s``) and close the plugin."""
        self._closing = True
        self._signal()
        self._thread.join(timeout=timeout_s)
        self._close_plugin()


class _Inline(_Handler):
    """An ``inline`` plugin, called on the submitter's thread: nothing is queued, so nothing is dropped here (the
    plugin counts what it could not send); an exception switches it off as on a thread of its own."""

    dropped = 0

    def put(self, item: PosedFrame) -> None:
        self._handle(item)

    def close(self, timeout_s: float) -> None:
        self._close_plugin()


def _worker(plugin: FramePlugin, max_queued: int) -> _Worker | _Inline:
    return _Inline(plugin) if getattr(plugin, "inline", False) else _Worker(plugin, max_queued)


class PluginRunner:
    """Runs each of ``plugins`` on a thread of its own (``inline`` ones on the submitter's); :meth:`submit` never
    blocks."""

    def __init__(self, plugins: Sequence[FramePlugin], max_queued: int = 4) -> None:
        self.max_queued = int(max_queued)
        self._workers = [_worker(p, self.max_queued) for p in plugins]

    def replace(self, plugins: Sequence[FramePlugin], timeout_s: float = 2.0) -> None:
        """Run ``plugins`` from now on: those already running go on undisturbed, the others are closed."""
        running = {id(w.plugin): w for w in self._workers}
        wanted = {id(p) for p in plugins}
        for worker in self._workers:
            if id(worker.plugin) not in wanted:
                worker.close(timeout_s)
        self._workers = [running.get(id(p)) or _worker(p, self.max_queued) for p in plugins]

    def __bool__(self) -> bool:
        return bool(self._workers)

    def submit(self, frame: PosedFrame) -> None:
        for worker in self._workers:
            worker.put(frame)

    @property
    def dropped(self) -> dict[str, int]:
        return {w.plugin.name: w.dropped for w in self._workers}

    @property
    def handled(self) -> dict[str, int]:
        return {w.plugin.name: w.handled for w in self._workers}

    @property
    def errors(self) -> dict[str, str]:
        """Plugins switched off by an exception, with its one-line text."""
        return {w.plugin.name: w.error for w in self._workers if w.error is not None}

    def close(self, timeout_s: float = 2.0) -> None:
        """Hand over what is queued, stop the threads and close every plugin."""
        for worker in self._workers:
            worker.close(timeout_s)


class LineLog:
    """A live JSON-lines log of posed frames (module docstring). Each line: ``t`` (capture clock, s), ``host_t``,
    ``q`` (J × [w, x, y, z], 6 decimals), ``root`` (skeleton units), ``held`` (indices of held joints), ``flags``;
    the first line also ``joints`` (names) and ``meters_per_unit``."""

    def __init__(self, target: str | os.PathLike[str], *, overwrite: bool = False) -> None:
        self.name = f"log:{target}"
        if str(target) == "-":
            self._stream, self._own = sys.stdout, False
        else:
            path = check_overwrite(target, overwrite)
            try:
                self._stream, self._own = open(path, "w", encoding="utf-8"), True
            except OSError as exc:
                raise OutputError(f"could not write {path}: {exc.strerror or exc}") from exc
        self._skeleton: Skeleton | None = None
        self.lines = 0

    def handle(self, frame: PosedFrame) -> None:
        line: dict = {"t": round(float(frame.time_s), 6), "host_t": round(float(frame.host_time_s), 6),
                      "q": np.round(frame.local_q, 6).tolist(), "root": np.round(frame.root_pos, 6).tolist(),
                      "held": np.flatnonzero(frame.held).tolist(), "flags": sorted(frame.flags)}
        if frame.skeleton is not self._skeleton:
            self._skeleton = frame.skeleton
            line = {"joints": list(frame.skeleton.names), "meters_per_unit": frame.meters_per_unit, **line}
        self._stream.write(json.dumps(line, separators=(",", ":")) + "\n")
        self._stream.flush()
        self.lines += 1

    def close(self) -> None:
        if self._own:
            self._stream.close()
