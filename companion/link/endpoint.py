"""The autopilot connection string, parsed: pure, without pymavlink, so that the
configuration can check it where `companion config check` sees it, not only when the link
opens.

Forms (pymavlink's): `udpin:HOST:PORT` (listen; `udp:` is the same), `udpout:HOST:PORT` (send
to), `tcp:HOST:PORT` (connect to), or a serial device path (`/dev/ttyAMA0`, `COM3`),
optionally with its baud rate after a comma (`/dev/ttyAMA0,57600`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

EndpointKind = Literal["udpin", "udpout", "tcp", "serial"]


class EndpointError(ValueError):
    """A connection string that names no endpoint; `reason` says why."""

    def __init__(self, url: str, reason: str) -> None:
        self.url = url
        self.reason = reason
        super().__init__(f"bad connection string {url!r}: {reason}")


@dataclass(frozen=True, slots=True)
class Endpoint:
    """Where the link goes: a UDP or TCP `host` and `port`, or a serial `device` at `baud`."""

    kind: EndpointKind
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


_KINDS: dict[str, EndpointKind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
}


def _host_port(url: str, rest: str) -> tuple[str, int]:
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise EndpointError(url, "expected HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise EndpointError(url, f"port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise EndpointError(url, f"port {port} out of range")
    return host, port


def parse_endpoint(url: str, *, baud: int = 921600) -> Endpoint:
    """The endpoint `url` names (`baud` for a serial device that gives none); raises
    `EndpointError` for anything else."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme in _KINDS:
        host, port = _host_port(url, rest)
        return Endpoint(_KINDS[scheme], host=host, port=port)
    if url.startswith("/") or url.upper().startswith("COM"):
        device, _, baud_text = url.partition(",")
        if baud_text:
            try:
                baud = int(baud_text)
            except ValueError:
                raise EndpointError(url, f"baud {baud_text!r} is not a number") from None
        if baud <= 0:
            raise EndpointError(url, f"baud {baud} is not positive")
        return Endpoint("serial", device=device, baud=baud)
    raise EndpointError(url, "expected udpin:, udpout:, tcp: or a serial device path")
