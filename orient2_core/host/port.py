"""Opening a basestation's serial port: exclusively, so a port another program holds is refused at once.

Deliberately light (pyserial and the error types, no numpy): the command line opens the port before it loads the
rest of the host, so a second command on a busy port is refused in the time an interpreter takes to start, even on
a loaded machine, and never after reading a byte a running capture needs.
"""

from __future__ import annotations

import errno

import serial

from orient2_core.errors import LinkError

#: The reader thread's read timeout: how long a read waits for the first byte before it looks at its flags again.
READ_TIMEOUT_S = 0.02
#: The basestation's serial rate (a USB CDC port ignores it; a real UART needs it).
BAUDRATE = 1_000_000


def open_port(url: str, *, baudrate: int = BAUDRATE) -> serial.SerialBase:
    """Open a serial device path or pyserial URL exclusively (raises :class:`LinkError`: busy, or cannot open)."""
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=READ_TIMEOUT_S, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        if getattr(exc, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
            raise LinkError(f"{url} is busy: another program (another orient2 command?) has it open") from exc
        raise LinkError(f"cannot open {url}: {exc}") from exc
