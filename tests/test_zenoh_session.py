"""companion.zenoh.session: endpoints, a router and a client Bus on loopback, the Inbox."""

import json
import select
from pathlib import Path

import pytest

from sitl_mock.runs.fly_mock import free_port  # noqa: E402

pytest.importorskip("zenoh")

from companion.zenoh import px4_msgs  # noqa: E402
from companion.zenoh.session import Bus, Inbox, ZenohError, parse_endpoint  # noqa: E402

TRAFFIC = Path(__file__).parent / "data" / "px4_zenoh_2026-05" / "traffic.json"
WAIT_S = 10.0      # a guard against a hang, not a measurement


def test_parse_endpoint():
    assert parse_endpoint("zenoh:tcp/127.0.0.1:7447") == ("router", "tcp/127.0.0.1:7447")
    assert parse_endpoint("zenoh+client:tcp/10.0.0.2:7500") == ("client", "tcp/10.0.0.2:7500")


@pytest.mark.parametrize("url", ["udp:127.0.0.1:14540", "zenoh:", "zenoh:tcp/127.0.0.1", "zenoh:tcp/:7447",
                                 "zenoh:tcp/127.0.0.1:0", "zenoh:tcp/127.0.0.1:70000", "zenoh:serial/ttyUSB0",
                                 "zenoh+peer:tcp/127.0.0.1:7447", "", "zenoh:tcp/127.0.0.1:x"])
def test_bad_endpoints_are_one_line(url):
    with pytest.raises(ValueError) as err:
        parse_endpoint(url)
    assert "\n" not in str(err.value)


@pytest.fixture
def pair():
    port = free_port()
    router = Bus("router", f"tcp/127.0.0.1:{port}")
    client = Bus("client", f"tcp/127.0.0.1:{port}")
    yield router, client, port
    client.close()
    router.close()


def test_router_and_client_exchange_payloads(pair):
    router, client, _ = pair
    assert router.wait_peer(WAIT_S, "client") and client.wait_peer(WAIT_S, "router")
    up, down = Inbox(), Inbox()
    router.subscribe("0/fmu/in/**", lambda p: up.put("in", p))
    client.subscribe("0/fmu/out/x", lambda p: down.put("out", p))
    to_router, to_client = client.publisher("0/fmu/in/x"), router.publisher("0/fmu/out/x")
    payloads = [bytes([i]) * (i + 1) for i in range(50)]
    got = []
    for _ in range(int(WAIT_S / 0.05)):                # declarations propagate: resend until one arrives
        to_router(b"hello")
        if up.wait(0.05):
            break
    up.drain()
    for payload in payloads:
        to_router(payload)
        to_client(payload[::-1])
    while len(got) < len(payloads) and up.wait(WAIT_S):
        got += [item for item in up.drain() if item[1] != b"hello"]
    assert [p for _, p, _ in got] == payloads        # in order, none lost on loopback
    assert all(tag == "in" for tag, _, _ in got)
    arrivals = [t for _, _, t in got]
    assert arrivals == sorted(arrivals)
    down_got = []
    while len(down_got) < len(payloads) and down.wait(WAIT_S):
        down_got += down.drain()
    assert [p for _, p, _ in down_got][-len(payloads):] == [p[::-1] for p in payloads]


def test_inbox_wakeup_fd():
    inbox = Inbox()
    assert select.select([inbox], [], [], 0)[0] == []
    assert not inbox.wait(0)
    inbox.put("a", b"1")
    inbox.put("b", b"2")
    assert select.select([inbox], [], [], 0)[0] == [inbox]
    assert inbox.wait(0) and len(inbox) == 2
    items = inbox.drain()
    assert [(tag, payload) for tag, payload, _ in items] == [("a", b"1"), ("b", b"2")]
    assert items[0][2] <= items[1][2]
    assert select.select([inbox], [], [], 0)[0] == [] and inbox.drain() == []
    inbox.close()


def test_close_is_idempotent_and_final(pair):
    router, client, _ = pair
    send = client.publisher("a/b")
    client.close()
    client.close()
    assert client.connected_peers() == []
    with pytest.raises(ZenohError):
        client.publisher("a/c")
    with pytest.raises(ZenohError):
        client.subscribe("a/c", lambda p: None)
    del send


def test_port_taken_is_a_zenoh_error(pair):
    _, _, port = pair
    with pytest.raises(ZenohError) as err:
        Bus("router", f"tcp/127.0.0.1:{port}")
    assert "\n" not in str(err.value) and str(port) in str(err.value)


def test_client_without_router_is_a_zenoh_error():
    with pytest.raises(ZenohError) as err:
        Bus("client", f"tcp/127.0.0.1:{free_port()}")
    assert "\n" not in str(err.value)


def test_bad_mode():
    with pytest.raises(ValueError):
        Bus("peer", "tcp/127.0.0.1:7447")


def test_recorded_px4_payloads_decode():
    """Every payload PX4 sent of a type the codec knows decodes, and is at least its CDR size."""
    traffic = json.loads(TRAFFIC.read_text())
    types = {t.key("out"): t for t in px4_msgs.ALL}
    known = [key for key in traffic["keys"] if key in types]
    assert px4_msgs.VEHICLE_ANGULAR_VELOCITY.key("out") in known
    for key in known:
        for payload in traffic["keys"][key]["payloads_hex"]:
            raw = bytes.fromhex(payload)
            assert len(raw) >= types[key].payload_size
            types[key].decode(raw)
