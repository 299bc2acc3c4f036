"""The Zenoh link of the live processes: a session, bytes out on keys, bytes in through a queue.

``lamp base``, ``lamp robot``, ``lamp status`` and ``lamp operator`` each open one ``ZenohLink``.
It knows nothing of the messages (``openlamp.io.wire`` turns them into bytes): it publishes bytes on
a key, hands every sample of the keys it subscribed to into a thread-safe queue (Zenoh calls back in
its own threads; the process's loop reads the queue when it wants, so the link never blocks it), and
tells whether a peer is there through Zenoh's liveliness tokens: every process declares
``openlamp/alive/<name>`` and watches the tokens of the others. Multicast scouting is off, so that
processes find each other only through the endpoints they are given (a test's processes never meet
another test's). zenoh is imported here only: it is the ``live`` extra.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from openlamp.errors import ConfigError

if TYPE_CHECKING:
    from openlamp.runtime.zenoh_access import LinkSecurity

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
ALIVE = "openlamp/alive"


def stream_key(robot: str) -> str:
    """Robot -> base: the robot's sequenced items."""
    return f"openlamp/{robot}/stream"


def pose_key(robot: str) -> str:
    """Robot -> base: the robot's current pose (best effort)."""
    return f"openlamp/{robot}/pose"


def ack_key(robot: str) -> str:
    """Base -> robot: the highest contiguous seq the base logged."""
    return f"openlamp/{robot}/ack"


OPERATOR_KEY = "openlamp/operator"
SNAPSHOT_KEY = "openlamp/snapshot"
"""Operator -> base: write the outputs of now into a folder (a status-kind body: folder and stamp)."""
STATUS_KEY = "openlamp/status"


def default_mode(listen: Sequence[str], connect: Sequence[str]) -> Mode:
    """A process that listens is a peer; one that only connects is a client of what it connects to.

    Clients, because Zenoh's peers linked through a router reach each other directly (gossip): a
    client's traffic goes through what it connects to, so a router between robots and base is the
    one path, as a radio link would be.
    """
    return "peer" if listen else "client"


def zenoh_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: Mode | None = None,
    config_file: str | None = None,
    security: LinkSecurity | str | Path | None = None,
    robots: Sequence[str] | None = None,
) -> Any:
    """A zenoh.Config: ``config_file`` (Zenoh's own JSON5), the mode and endpoints over it, then the
    security file over those (``runtime.zenoh_access.apply_security``: TLS, user/password, and for
    the base, given its ``robots``, the access control that takes each robot's keys from it alone)."""
    import zenoh

    from openlamp.runtime.zenoh_access import apply_security

    if not listen and not connect and config_file is None:
        raise ConfigError("give --listen or --connect (a Zenoh endpoint such as tcp/127.0.0.1:7447)")
    try:
        config = zenoh.Config.from_file(config_file) if config_file is not None else zenoh.Config()
        config.insert_json5("mode", json.dumps(mode or default_mode(listen, connect)))
        if listen:
            config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        # Found only through the endpoints given: no process of another session joins by multicast.
        config.insert_json5("scouting/multicast/enabled", "false")
    except (zenoh.ZError, OSError, ValueError) as err:
        raise ConfigError(f"bad Zenoh configuration: {err}") from None
    apply_security(config, security, robots)
    return config


class ZenohLink:
    """One Zenoh session: publish bytes, queue what arrives, see which peers' tokens are alive.

    A peer (one that listens) opens at once. A client (one that only connects) whose endpoint does
    not answer yet keeps trying in a background thread, every ``retry_s``: a robot may start before
    the base or its router, and its loop runs meanwhile (what it publishes is dropped, and sent
    again from the outbox). Once open, Zenoh itself reconnects after the link drops.
    """

    def __init__(
        self,
        name: str,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        mode: Mode | None = None,
        config_file: str | None = None,
        inbox_size: int = 100_000,
        retry_s: float = 0.5,
        security: LinkSecurity | str | Path | None = None,
        robots: Sequence[str] | None = None,
    ) -> None:
        """Open a session as ``name`` (its liveliness token is ``openlamp/alive/<name>``), secured by
        ``security`` (a LinkSecurity or its file; docs/live_security.md); ``robots``: the base's, whose
        keys its session then takes from their own credentials only."""
        self.name = name
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(inbox_size)
        self.dropped = 0
        """Samples that found the inbox full (the loop fell that far behind)."""
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._publishers: dict[str, Any] = {}
        self._wanted: list[str] = []
        self._declared: list[Any] = []
        self._session: Any = None
        self._closed = threading.Event()
        self._where = ", ".join([*listen, *connect])
        chosen = mode or default_mode(listen, connect)
        self._config = zenoh_config(listen, connect, chosen, config_file, security, robots)
        if not self._try_open(retry=chosen == "client"):
            log.info("%s: %s does not answer yet; trying again every %g s", name, self._where, retry_s)
            threading.Thread(target=self._keep_trying, args=(retry_s,), daemon=True).start()

    def _try_open(self, retry: bool) -> bool:
        """Open the session; False when its endpoint does not answer and ``retry`` allows a retry."""
        import zenoh

        try:
            session = zenoh.open(self._config)
        except zenoh.ZError as err:
            if retry and "Unable to connect" in str(err):
                return False
            raise ConfigError(f"cannot open the Zenoh link ({self._where}): {err}") from None
        self._declare(session)
        return True

    def _keep_trying(self, retry_s: float) -> None:
        while not self._closed.wait(retry_s):
            try:
                if self._try_open(retry=True):
                    return
            except ConfigError as err:  # not a missing peer: nothing to wait for
                log.error("%s", err)
                return

    def _declare(self, session: Any) -> None:
        """The token, the token watch and every subscription asked for so far, on ``session``."""
        with self._lock:
            if self._closed.is_set():
                session.close()
                return
            self._session = session
            self._declared.append(session.liveliness().declare_token(f"{ALIVE}/{self.name}"))
            self._declared.append(
                session.liveliness().declare_subscriber(f"{ALIVE}/**", self._on_token, history=True)
            )
            for key_expr in self._wanted:
                self._declared.append(session.declare_subscriber(key_expr, self._on_sample))

    @property
    def is_open(self) -> bool:
        """Whether the session is open (a client may still be trying its endpoint)."""
        return self._session is not None and not self._closed.is_set()

    def _on_token(self, sample: Any) -> None:
        import zenoh

        peer = str(sample.key_expr).removeprefix(f"{ALIVE}/")
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(peer)
            else:
                self._alive.discard(peer)

    def alive(self, peer: str) -> bool:
        """Whether ``peer``'s liveliness token is seen now (its process is up and linked to this one)."""
        with self._lock:
            return peer in self._alive

    def peers(self) -> set[str]:
        """The names of every process whose token is seen now (this one's included)."""
        with self._lock:
            return set(self._alive)

    def publish(self, key: str, data: bytes) -> None:
        """Send ``data`` on ``key``; never blocks: with no route it is dropped (the outbox resends)."""
        session = self._session
        if session is None or self._closed.is_set():
            return
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._publishers[key] = session.declare_publisher(key)
        publisher.put(data)

    def subscribe(self, key_expr: str) -> None:
        """Queue every sample on ``key_expr`` (wildcards allowed) as (key, bytes) into ``inbox``."""
        with self._lock:
            self._wanted.append(key_expr)
            if self._session is not None:
                self._declared.append(self._session.declare_subscriber(key_expr, self._on_sample))

    def _on_sample(self, sample: Any) -> None:
        try:
            self.inbox.put_nowait((str(sample.key_expr), bytes(sample.payload.to_bytes())))
        except queue.Full:
            self.dropped += 1  # sequenced items come again from the outbox; a pose is only the latest

    def receive(self, timeout: float | None = None) -> tuple[str, bytes] | None:
        """The next (key, bytes) that arrived, waiting up to ``timeout`` seconds (None: nothing came)."""
        try:
            return self.inbox.get(timeout=timeout) if timeout else self.inbox.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        with self._lock:
            if self._closed.is_set():
                return
            self._closed.set()
            session, self._session = self._session, None
        if session is None:
            return
        # Each entity undeclared now, while the interpreter is whole: the threads zenoh runs the
        # callbacks in end here, not during the interpreter's shutdown (where a thread still taking
        # the GIL aborts the process: "FATAL: exception not rethrown").
        entities = [*self._publishers.values(), *reversed(self._declared)]
        self._publishers.clear()
        self._declared.clear()
        try:
            for entity in entities:
                entity.undeclare()
            session.close()
        except Exception as err:  # a session that fails to close is still gone for this process
            log.warning("closing the Zenoh session: %s", err)

    def __enter__(self) -> ZenohLink:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
