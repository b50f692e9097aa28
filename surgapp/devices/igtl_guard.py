"""An OpenIGTLink client that survives a peer sending garbage: bad messages counted, not printed; sizes capped.

pyigtl 0.3's client prints a traceback for every message it cannot parse (thousands a second from a peer
that sends random bytes) and reads whatever body size a header claims, so a header claiming 4 GiB makes it
allocate that much.  This subclass checks each header before reading its body (a known message type, a
printable device name, a body no larger than ``MAX_BODY_BYTES``), counts what it refuses with the first
reason, drops the connection (the byte stream is out of step after garbage) and lets pyigtl reconnect.
The devices report the count once ("N malformed messages from HOST:PORT") instead of a flood.
"""

from __future__ import annotations

import socket
import threading
from typing import Any

#: The largest body we accept: a 4096 x 4096 RGBA image (64 MiB) is past any video an IGTL peer streams.
MAX_BODY_BYTES = 64 << 20

_CLASS: Any = None


class MalformedMessage(ValueError):
    """A message that does not follow OpenIGTLink; its text says what was wrong."""


def guarded_client(host: str, port: int) -> Any:
    """A started pyigtl client of ``host:port`` that counts malformed messages (``.malformed``)."""
    global _CLASS
    if _CLASS is None:
        _CLASS = _make_class()
    return _CLASS(host=host, port=port)


def _make_class() -> type:
    import pyigtl
    from pyigtl.messages import MessageBase

    class GuardedClient(pyigtl.OpenIGTLinkClient):
        def __init__(self, *args: Any, **kw: Any) -> None:
            self.malformed = 0
            self.first_problem: str | None = None
            self._count_lock = threading.Lock()
            super().__init__(*args, **kw)

        def _receive_message_from_socket(self, ssocket: Any) -> bool:
            try:
                return self._receive_checked(ssocket)
            except socket.timeout:
                return False
            except (MalformedMessage, ValueError, KeyError, IndexError, UnicodeDecodeError, OverflowError,
                    TypeError, AttributeError) as exc:  # what unpacking garbage raises inside pyigtl
                self._refuse(str(exc) or type(exc).__name__)
                return False

        def _refuse(self, problem: str) -> None:
            with self._count_lock:
                self.malformed += 1
                if self.first_problem is None:
                    self.first_problem = problem
            self._communication_error_occurred()  # out of step: reconnect and start afresh
            try:
                if self.socket is not None:
                    self.socket.close()
            except OSError:
                pass
            self.socket = None

        def _receive_checked(self, ssocket: Any) -> bool:
            header = _recv_exactly(ssocket, MessageBase.IGTL_HEADER_SIZE, first=True)
            if header is None:
                return False
            fields = MessageBase.parse_header(header)
            kind, name, size = fields["message_type"], fields["device_name"], int(fields["body_size"])
            if not kind.isprintable() or not kind or fields["header_version"] not in (1, 2, 3):
                raise MalformedMessage(f"not an OpenIGTLink header (type {kind[:12]!r}, "
                                       f"version {fields['header_version']})")
            if not name.isprintable():
                raise MalformedMessage(f"device name {name[:20]!r} is not text")
            if size > MAX_BODY_BYTES:
                raise MalformedMessage(f"{kind} message claims a {size / 2**20:.0f} MiB body "
                                       f"(at most {MAX_BODY_BYTES >> 20} MiB accepted)")
            body = _recv_exactly(ssocket, size, timeout_s=self.body_receive_timeout_sec)
            if body is None:
                return False
            message = MessageBase.create_message(kind)
            if message is None:
                raise MalformedMessage(f"unknown message type {kind!r}")
            message.unpack(fields, body)
            with self.lock_incoming_messages:
                self.incoming_messages[message.device_name] = message
            return True

    return GuardedClient


def _recv_exactly(sock: Any, n: int, *, first: bool = False, timeout_s: float = 10.0) -> bytes | None:
    """``n`` bytes from ``sock``; None when the peer closed it (or, for a header, when nothing is pending)."""
    import time
    chunks, got, last = [], 0, time.monotonic()
    while got < n:
        try:
            chunk = sock.recv(min(n - got, 1 << 20))
        except socket.timeout:
            if first and got == 0:
                raise
            if time.monotonic() - last > timeout_s:
                raise MalformedMessage(f"message stopped after {got} of {n} bytes") from None
            continue
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
        last = time.monotonic()
    return b"".join(chunks)
