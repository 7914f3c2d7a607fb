"""A node's crystal oscillator — every device's and the basestation's — the one place that converts between true
(simulation) time and a node's own clock: ``local = offset_s + t · (1 + ppm · 10⁻⁶)``.

The firmware stamps samples with its local clock; the MAC (``link.mac``) schedules each node's radio events on it.
Both methods take a float or a numpy array.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np

__all__ = ["Clock"]

T = TypeVar("T", float, np.ndarray)


@dataclass(frozen=True)
class Clock:
    """``ppm``: frequency error (parts per million, + runs fast); ``offset_s``: the local time at true time 0."""

    ppm: float = 0.0
    offset_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "_rate", 1.0 + self.ppm * 1e-6)  # the MAC converts several times per packet

    @property
    def rate(self) -> float:
        """Local seconds per true second."""
        return self._rate

    def local(self, t_s: T) -> T:
        """The node's local time at true time ``t_s``."""
        return self.offset_s + t_s * self._rate

    def global_time(self, local_s: T) -> T:
        """The true time at which the node's clock reads ``local_s``."""
        return (local_s - self.offset_s) / self._rate
