"""The Zenoh link between real processes on loopback: bytes both ways, liveliness, a clean close."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from openlamp.errors import ConfigError
from openlamp.runtime.zenoh_link import ZenohLink, ack_key, stream_key, zenoh_config
from openlamp.runtime.zenoh_router import free_local_port

# A robot-like process: connects, publishes 20 items on its stream, waits for the echo on its ack key.
ECHO_CLIENT = textwrap.dedent(
    """
    import sys, time
    from openlamp.runtime.zenoh_link import ZenohLink, ack_key, stream_key
    link = ZenohLink("r1", connect=[sys.argv[1]])
    link.subscribe(ack_key("r1"))
    deadline = time.monotonic() + 15
    while not link.alive("base") and time.monotonic() < deadline:
        time.sleep(0.05)
    got = set()
    while len(got) < 20 and time.monotonic() < deadline:
        for i in range(20):
            if i not in got:
                link.publish(stream_key("r1"), b"item %d" % i)
        item = link.receive(0.3)
        while item is not None:
            got.add(int(item[1].split()[1]))
            item = link.receive()
    link.close()
    sys.exit(0 if len(got) == 20 else 3)
    """
)


def test_two_processes_exchange_bytes_and_see_each_other() -> None:
    port = free_local_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with ZenohLink("base", listen=[endpoint]) as base:
        base.subscribe("openlamp/*/stream")
        child = subprocess.Popen([sys.executable, "-c", ECHO_CLIENT, endpoint])
        try:
            deadline = time.monotonic() + 20
            seen: set[bytes] = set()
            while child.poll() is None and time.monotonic() < deadline:
                item = base.receive(0.2)
                if item is None:
                    continue
                key, data = item
                assert key == stream_key("r1")
                seen.add(data)
                base.publish(ack_key("r1"), data)  # echoed back: the robot counts what came home
            assert base.alive("base")
            assert child.wait(timeout=5) == 0
        finally:
            if child.poll() is None:
                child.kill()
        assert len(seen) == 20
        # The robot's token went with its session.
        deadline = time.monotonic() + 5
        while base.alive("r1") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not base.alive("r1")


def test_publishing_with_no_peer_never_blocks() -> None:
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    with ZenohLink("lonely", listen=[endpoint]) as link:
        started = time.monotonic()
        for _ in range(200):
            link.publish(stream_key("lonely"), bytes(100_000))
        assert time.monotonic() - started < 2.0
        assert link.receive() is None
    link.publish(stream_key("lonely"), b"after close")  # ignored, not an error


def test_no_endpoint_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="--listen or --connect"):
        zenoh_config()


def test_a_bad_endpoint_is_a_config_error() -> None:
    with pytest.raises(ConfigError):
        ZenohLink("x", listen=["nonsense/::"])


def test_a_client_started_before_its_peer_links_once_the_peer_is_up() -> None:
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    with ZenohLink("early", connect=[endpoint], retry_s=0.1) as early:
        assert not early.is_open
        early.subscribe(ack_key("early"))
        early.publish(stream_key("early"), b"dropped")  # no session yet: dropped, not an error
        with ZenohLink("base", listen=[endpoint]) as base:
            deadline = time.monotonic() + 10
            while not early.alive("base") and time.monotonic() < deadline:
                time.sleep(0.05)
            assert early.is_open and early.alive("base")
            got = None
            while got is None and time.monotonic() < deadline:  # until its subscription has reached the base
                base.publish(ack_key("early"), b"hello")
                got = early.receive(0.2)
            assert got == (ack_key("early"), b"hello")


def test_with_user_password_authentication_a_peer_without_credentials_is_refused(tmp_path: Path) -> None:
    (tmp_path / "credentials.txt").write_text("alpha:alpha-secret\nbase:base-secret\n")
    configs = {
        "base": f'user: "base", password: "base-secret", dictionary_file: "{tmp_path / "credentials.txt"}"',
        "alpha": 'user: "alpha", password: "alpha-secret"',
        "intruder": 'user: "alpha", password: "guessed"',
    }
    for name, usrpwd in configs.items():
        (tmp_path / f"{name}.json5").write_text(
            f"{{ transport: {{ auth: {{ usrpwd: {{ {usrpwd} }} }} }} }}\n"
        )
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    with ZenohLink("base", listen=[endpoint], config_file=str(tmp_path / "base.json5")) as base:
        base.subscribe("openlamp/*/stream")
        peers = {
            "alpha": ZenohLink("alpha", connect=[endpoint], config_file=str(tmp_path / "alpha.json5")),
            "intruder": ZenohLink(
                "intruder", connect=[endpoint], config_file=str(tmp_path / "intruder.json5")
            ),
            "anonymous": ZenohLink("anonymous", connect=[endpoint]),
        }
        try:
            deadline = time.monotonic() + 10
            while not base.alive("alpha") and time.monotonic() < deadline:
                time.sleep(0.05)
            assert base.alive("alpha")
            heard = set()
            until = time.monotonic() + 3.0  # time enough for the others to be let in, were they
            while time.monotonic() < until:
                for name, link in peers.items():
                    link.publish(stream_key(name), name.encode())
                while (item := base.receive(0.1)) is not None:
                    heard.add(item[1])
            assert b"alpha" in heard
            assert not base.alive("intruder") and not base.alive("anonymous")
            assert b"intruder" not in heard and b"anonymous" not in heard
        finally:
            for link in peers.values():
                link.close()


def test_the_security_file_is_applied_and_checked_before_the_link_opens(tmp_path: Path) -> None:
    security = tmp_path / "security.yaml"
    security.write_text("tls:\n  ca: missing-ca.pem\n")
    with pytest.raises(ConfigError):  # a TLS set-up with no CA file, next to a plain tcp/ endpoint
        ZenohLink("base", listen=[f"tcp/127.0.0.1:{free_local_port()}"], security=security)
