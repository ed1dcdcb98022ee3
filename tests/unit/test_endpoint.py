"""The autopilot connection string: parsed once, checked with the settings."""

from __future__ import annotations

import pytest

from companion.config import ConfigError, load_config
from companion.link.endpoint import Endpoint, EndpointError, parse_endpoint
from companion.link.mavlink import ConnectionUrlError, open_transport
from companion.link.mavsdk_backend import mavsdk_url


def test_each_form_names_its_endpoint() -> None:
    assert parse_endpoint("udpin:0.0.0.0:14550") == Endpoint("udpin", "0.0.0.0", 14550)
    assert parse_endpoint("udp:127.0.0.1:14550") == Endpoint("udpin", "127.0.0.1", 14550)
    assert parse_endpoint("udpout:127.0.0.1:14555") == Endpoint("udpout", "127.0.0.1", 14555)
    assert parse_endpoint("tcp:[::1]:5760").port == 5760
    serial = Endpoint("serial", device="/dev/ttyAMA0", baud=57600)
    assert parse_endpoint("/dev/ttyAMA0,57600") == serial
    assert parse_endpoint("/dev/ttyAMA0", baud=57600) == serial
    assert parse_endpoint("COM3").device == "COM3"


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("udpin:14550", "expected HOST:PORT"),
        ("tcp:host:port", "port 'port' is not a number"),
        ("udpout:h:70000", "port 70000 out of range"),
        ("/dev/ttyAMA0,fast", "baud 'fast' is not a number"),
        ("/dev/ttyAMA0,0", "baud 0 is not positive"),
        ("carrier-pigeon", "expected udpin:, udpout:, tcp: or a serial device path"),
    ],
)
def test_a_string_that_names_no_endpoint_is_refused_everywhere(url: str, reason: str) -> None:
    with pytest.raises(EndpointError) as caught:
        parse_endpoint(url)
    assert caught.value.reason == reason
    # the link and the MAVSDK backend parse it the same way, with the link's error
    for parse in (open_transport, mavsdk_url):
        with pytest.raises(ConnectionUrlError, match=reason):
            parse(url)
    # and the settings refuse it, against the key: `config check` passed "udpin:14550"
    # and the service learnt of it only when the link opened
    with pytest.raises(ConfigError, match=f"url: bad connection string {url!r}"):
        load_config(overrides=[f'autopilot.url="{url}"'])


def test_mavsdk_gets_each_endpoint_in_its_own_form() -> None:
    assert mavsdk_url("udpin:0.0.0.0:14540") == "udpin://0.0.0.0:14540"
    assert mavsdk_url("udp:0.0.0.0:14540") == "udpin://0.0.0.0:14540"
    assert mavsdk_url("udpout:127.0.0.1:14580") == "udpout://127.0.0.1:14580"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("/dev/ttyACM0", 115200) == "serial:///dev/ttyACM0:115200"
    assert mavsdk_url("/dev/ttyACM0,57600", 115200) == "serial:///dev/ttyACM0:57600"
