"""Capture sources: what ``record``, ``stream`` and the add-on read frames from, and :func:`open_source`, which
turns a port or URL into one.

A source is anything shaped like :class:`~orient2_core.host.network.Network` (:class:`CaptureSource`): a
basestation on a serial port or pyserial URL (``/dev/ttyUSB0``, ``socket://host:port``), or a VMC sender
(``vmc://HOST:PORT``, :class:`~orient2_core.host.vmc.VmcSource`). Both yield the same
:class:`~orient2_core.host.network.Frame` objects, so mapping, calibration, the journal and bake do not know
which it was.
"""

from __future__ import annotations

import queue
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Protocol

from orient2_core.host.port import open_port

if TYPE_CHECKING:  # the host proper (numpy) loads only once a port is ours: see open_network
    from orient2_core.host.network import DeviceInfo, DeviceStatus, Frame, LinkStats, Network, PowerEvent

__all__ = ["VMC_SCHEME", "CaptureSource", "open_network", "open_source"]

VMC_SCHEME = "vmc://"


class CaptureSource(Protocol):
    """The capture-source seam (:class:`Network` satisfies it; so does ``VmcSource``)."""

    queue: queue.Queue[Frame]
    power_events: queue.Queue[PowerEvent]

    def discover(self, window_ms: int = 200) -> list[DeviceInfo]: ...

    def start(self, devices: Iterable[int], rate_hz: float = 64.0, slot_us: int = 0) -> None: ...

    @property
    def capturing(self) -> bool: ...

    def stop(self, *, read_status: bool = True) -> LinkStats: ...

    def stats(self) -> LinkStats: ...

    def capture_left_s(self, device: int, status: DeviceStatus | None = None) -> float | None: ...

    def frames(self, seconds: float | None = None, *, timeout_s: float | None = None) -> Iterator[Frame]: ...

    def add_callback(self, callback: Callable[[Frame], None]) -> None: ...

    @property
    def error(self) -> Exception | None: ...

    def close(self) -> None: ...

    def __enter__(self) -> CaptureSource: ...

    def __exit__(self, *exc: object) -> None: ...


def open_network(url: str, *, timeout_s: float = 2.0) -> Network:
    """The basestation on serial port or pyserial URL ``url``, its port taken (exclusively) before the rest of the
    host is loaded: a busy port is refused in the time an interpreter takes to start, however loaded the machine."""
    port = open_port(url)
    try:
        from orient2_core.host.network import Network

        return Network(port, timeout_s=timeout_s)
    except BaseException:
        port.close()
        raise


def open_source(url: str, *, timeout_s: float = 2.0) -> CaptureSource:
    """Open ``url``: ``vmc://HOST:PORT`` listens for a VMC sender, anything else is a basestation's serial port
    or pyserial URL (:func:`open_network`)."""
    if url.lower().startswith(VMC_SCHEME):
        from orient2_core.host.vmc import VmcSource

        return VmcSource.open(url, timeout_s=timeout_s)
    return open_network(url, timeout_s=timeout_s)
