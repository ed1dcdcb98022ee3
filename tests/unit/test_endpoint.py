"""The autopilot connection string: parsed once, checked with the settings."""

from __future__ import annotations

import asyncio
import json
import re
import socket

import pytest

from companion.config import ConfigError, load_config
from companion.link.endpoint import Endpoint, EndpointError, parse_endpoint
from companion.link.mavlink import ConnectionUrlError, open_transport
from companion.link.mavsdk_backend import mavsdk_url


def test_each_form_names_its_endpoint() -> None:
    assert parse_endpoint("udpin:0.0.0.0:14550") == Endpoint("udpin", "0.0.0.0", 14550)
    assert parse_endpoint("udp:127.0.0.1:14550") == Endpoint("udpin", "127.0.0.1", 14550)
    assert parse_endpoint("udpout:127.0.0.1:14555") == Endpoint("udpout", "127.0.0.1", 14555)
    assert parse_endpoint("tcp:[::1]:5760") == Endpoint("tcp", "::1", 5760)
    assert parse_endpoint("udpin:0.0.0.0:0").port == 0  # bind any free port
    serial = Endpoint("serial", device="/dev/ttyAMA0", baud=57600)
    assert parse_endpoint("/dev/ttyAMA0,57600") == serial
    assert parse_endpoint("/dev/ttyAMA0", baud=57600) == serial
    assert parse_endpoint("COM3").device == "COM3"
    assert parse_endpoint("\\\\.\\COM12,57600") == Endpoint(
        "serial", device="\\\\.\\COM12", baud=57600
    )


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("udpin:14550", "expected HOST:PORT"),
        ("tcp:host:port", "port 'port' is not a number"),
        ("udpout:h:70000", "port 70000 out of range"),
        ("/dev/ttyAMA0,fast", "baud 'fast' is not a number"),
        ("/dev/ttyAMA0,0", "baud 0 is not positive"),
        ("carrier-pigeon", "expected udpin:, udpout:, tcp: or a serial device path"),
        # these passed, and the link could not open them: a host with its brackets, an IPv6
        # host on the IPv4 UDP sockets, a stray colon taken into the host, port 0 as a peer,
        # a sign in the port, a host name taken for a Windows serial port
        ("udpin:[::]:14550", "UDP links take IPv4 hosts only (tcp: takes IPv6)"),
        ("udpin:::1:14550", "host '::1' has a ':' (an IPv6 host goes in brackets"),
        ("udpin:127.0.0.1:14550:9", "host '127.0.0.1:14550' has a ':'"),
        ("tcp:[localhost]:5760", "[localhost] is not an IPv6 address"),
        ("tcp:[a:b]:5760", "[a:b] is not an IPv6 address"),
        ("udpout:127.0.0.1:0", "port 0 names no peer"),
        ("tcp:127.0.0.1:+5760", "port '+5760' is not a number"),
        ("/dev/ttyAMA0,+57600", "baud '+57600' is not a number"),
        ("Command:5760", "expected udpin:, udpout:, tcp: or a serial device path"),
        # split at its last ':': "host '[:' has a ':'"
        ("tcp:[::1]", "expected [HOST]:PORT (an IPv6 host in brackets, a port after)"),
    ],
)
def test_a_string_that_names_no_endpoint_is_refused_everywhere(url: str, reason: str) -> None:
    with pytest.raises(EndpointError) as caught:
        parse_endpoint(url)
    assert caught.value.reason.startswith(reason)
    # the link and the MAVSDK backend parse it the same way, with the link's error
    for parse in (open_transport, mavsdk_url):
        with pytest.raises(ConnectionUrlError, match=re.escape(reason)):
            parse(url)
    # and the settings refuse it, against the key: `config check` passed "udpin:14550"
    # and the service learnt of it only when the link opened
    with pytest.raises(ConfigError, match=re.escape(f"url: bad connection string {url!r}")) as info:
        load_config(overrides=[f'autopilot.url="{url}"'])
    # named by its own key (it was the section's, "autopilot: Value error, url: ...")
    (problem,) = info.value.problems
    assert (problem.key, problem.reason.startswith("bad connection string")) == (
        "autopilot.url",
        True,
    )


def test_mavsdk_gets_each_endpoint_in_its_own_form() -> None:
    assert mavsdk_url("udpin:0.0.0.0:14540") == "udpin://0.0.0.0:14540"
    assert mavsdk_url("udp:0.0.0.0:14540") == "udpin://0.0.0.0:14540"
    assert mavsdk_url("udpout:127.0.0.1:14580") == "udpout://127.0.0.1:14580"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("/dev/ttyACM0", 115200) == "serial:///dev/ttyACM0:115200"
    assert mavsdk_url("/dev/ttyACM0,57600", 115200) == "serial:///dev/ttyACM0:57600"


def test_an_ipv6_tcp_host_connects_and_mavsdk_refuses_it() -> None:
    async def connect() -> bytes:
        got: asyncio.Queue[bytes] = asyncio.Queue()

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            await got.put(await reader.read(3))
            writer.close()

        server = await asyncio.start_server(serve, "::1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server:
            t = open_transport(f"tcp:[::1]:{port}")  # "[::1]" was the host, unresolvable
            assert t.description == f"tcp:[::1]:{port}"  # as given ("tcp:::1:..." before)
            await t.open()
            try:
                assert t.send(b"abc")
                return await asyncio.wait_for(got.get(), 5.0)
            finally:
                await t.close()

    if not socket.has_ipv6:
        pytest.skip("no IPv6 here")
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback here")
    assert asyncio.run(connect()) == b"abc"
    with pytest.raises(ConnectionUrlError, match="MAVSDK backend takes IPv4 hosts only"):
        mavsdk_url("tcp:[::1]:5760")
    with pytest.raises(ConfigError, match="MAVSDK backend takes IPv4 hosts only"):
        load_config(overrides=['autopilot.url="tcp:[::1]:5760"', "autopilot.backend=mavsdk"])
    assert load_config(overrides=['autopilot.url="tcp:[::1]:5760"']).autopilot.url


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        # MAVSDK's own parser refuses these (ours takes them, for the pymavlink backend); they
        # passed `config check` with backend = "mavsdk" and failed when MAVSDK opened them
        ("udpin:0.0.0.0:0", "takes no port 0"),
        ("udpout:0.0.0.0:14550", "cannot send to 0.0.0.0"),
        ("com3", "takes /dev/... or COMn serial devices"),
        ("\\\\.\\COM12,57600", "takes /dev/... or COMn serial devices"),
        (
            "/dev/serial/by-path/platform-fd500000.pcie-pci-0000:01:00.0-usb-0:1.3:1.0-port0",
            "cannot take a device path with a ':'",
        ),
    ],
)
def test_what_mavsdk_cannot_open_is_refused_with_its_backend(url: str, reason: str) -> None:
    assert parse_endpoint(url)  # a connection string the pymavlink backend opens
    with pytest.raises(ConnectionUrlError, match=re.escape(reason)):
        mavsdk_url(url)
    with pytest.raises(ConfigError, match=re.escape(reason)):
        load_config(overrides=[f"autopilot.url={json.dumps(url)}", "autopilot.backend=mavsdk"])
    assert load_config(overrides=[f"autopilot.url={json.dumps(url)}"]).autopilot.url == url
