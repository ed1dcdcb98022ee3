"""The autopilot connection string, parsed: pure, without pymavlink, so that the
configuration can check it where `companion config check` sees it, not only when the link
opens.

Forms (pymavlink's): `udpin:HOST:PORT` (listen; `udp:` is the same), `udpout:HOST:PORT` (send
to), `tcp:HOST:PORT` (connect to; an IPv6 host in brackets, `tcp:[::1]:5760`), or a serial
device (`/dev/ttyAMA0`, `COM3`), optionally with its baud rate after a comma
(`/dev/ttyAMA0,57600`). UDP hosts are IPv4 (the UDP transport's sockets are).
"""

from __future__ import annotations

import ipaddress
import re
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


#: a Windows serial port: COM3, or \\.\COM12 (ports past 9)
_WINDOWS_PORT = re.compile(r"(\\\\\.\\)?COM[0-9]+", re.IGNORECASE)
_KINDS: dict[str, EndpointKind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
}


def _host_port(url: str, kind: EndpointKind, rest: str) -> tuple[str, int]:
    if rest.startswith("[") and "]:" not in rest:
        # (split at its last ':', [::1] was the host "[:" and the port "1]")
        raise EndpointError(url, "expected [HOST]:PORT (an IPv6 host in brackets, a port after)")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise EndpointError(url, "expected HOST:PORT")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]  # an IPv6 address, as in URLs
        if kind != "tcp":
            raise EndpointError(url, "UDP links take IPv4 hosts only (tcp: takes IPv6)")
        try:
            ipaddress.IPv6Address(host.split("%")[0])  # (a zone index, %eth0, is allowed)
        except ValueError:
            raise EndpointError(url, f"[{host}] is not an IPv6 address") from None
    elif ":" in host or "[" in host or "]" in host:
        raise EndpointError(
            url, f"host {host!r} has a ':' (an IPv6 host goes in brackets: tcp:[::1]:5760)"
        )
    if not (port_text.isascii() and port_text.isdigit()):
        raise EndpointError(url, f"port {port_text!r} is not a number")
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise EndpointError(url, f"port {port} out of range")
    if port == 0 and kind != "udpin":
        raise EndpointError(url, "port 0 names no peer (only udpin: may bind any free port)")
    return host, port


def parse_endpoint(url: str, *, baud: int = 921600) -> Endpoint:
    """The endpoint `url` names (`baud` for a serial device that gives none); raises
    `EndpointError` for anything else."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme in _KINDS:
        kind = _KINDS[scheme]
        host, port = _host_port(url, kind, rest)
        return Endpoint(kind, host=host, port=port)
    device, _, baud_text = url.partition(",")
    if url.startswith("/") or _WINDOWS_PORT.fullmatch(device):
        if baud_text:
            if not (baud_text.isascii() and baud_text.isdigit()):
                raise EndpointError(url, f"baud {baud_text!r} is not a number")
            baud = int(baud_text)
        if baud <= 0:
            raise EndpointError(url, f"baud {baud} is not positive")
        return Endpoint("serial", device=device, baud=baud)
    raise EndpointError(url, "expected udpin:, udpout:, tcp: or a serial device path")


def mavsdk_problem(end: Endpoint) -> str | None:
    """Why MAVSDK's own connection-string parser would refuse `end` (which ours takes), or
    None: it splits a host from its port and a serial device from its baud at the first ':'
    (so no IPv6 host, no ':' in a device path, as Raspberry Pi /dev/serial/by-path names
    have), takes no port 0 and does not send to 0.0.0.0, and takes serial devices that start
    with '/' or are COM and a number."""
    if end.kind == "serial":
        if ":" in end.device:
            return (
                f"the MAVSDK backend cannot take a device path with a ':' ({end.device}): "
                "use its /dev/serial/by-id/ name or the /dev/tty device"
            )
        if not (end.device.startswith("/") or re.fullmatch(r"COM[0-9]+", end.device)):
            return f"the MAVSDK backend takes /dev/... or COMn serial devices, not {end.device}"
        return None
    if ":" in end.host:
        return "the MAVSDK backend takes IPv4 hosts only (backend = pymavlink takes IPv6)"
    if end.port == 0:
        return "the MAVSDK backend takes no port 0"
    if end.kind != "udpin" and end.host == "0.0.0.0":
        return "the MAVSDK backend cannot send to 0.0.0.0: name the peer's address"
    return None
