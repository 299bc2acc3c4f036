"""A Zenoh router of openlamp's own, for a relay between robots and base when no ``zenohd`` is at hand.

``python -m openlamp.runtime.zenoh_router LISTEN [CONNECT]`` runs a Zenoh session in router mode that
listens on LISTEN (and links to CONNECT, such as the base's endpoint) until SIGTERM. The tests and
``benchmarks/live.py`` kill and restart one to cut a robot's link.
"""

from __future__ import annotations

import signal
import socket
import sys
import threading
from collections.abc import Sequence

from openlamp.runtime.zenoh_link import zenoh_config


def free_local_port() -> int:
    """A TCP port on the loopback nobody listens on now (for a local base or router)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def serve_router(listen: str, connect: Sequence[str] = (), lifetime_s: float = 3600.0) -> None:
    """Run a Zenoh router on ``listen``, linked to ``connect``, until SIGTERM or ``lifetime_s``."""
    import zenoh

    session = zenoh.open(zenoh_config([listen], connect, mode="router"))
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        done.wait(lifetime_s)
    finally:
        session.close()  # type: ignore[no-untyped-call]


if __name__ == "__main__":
    serve_router(sys.argv[1], sys.argv[2:])
