"""Access control on the Zenoh link: security files checked, and real sessions on loopback refusing strangers.

The certificates are made here with ``cryptography`` (a CA, the base's, a robot's, and a stranger's
from another CA), never with openssl. Every session test is bounded by deadlines and closes its
sessions itself.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import shutil
import statistics
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

zenoh = pytest.importorskip("zenoh")
x509 = pytest.importorskip("cryptography.x509")

from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID  # noqa: E402

from openlamp.errors import ConfigError  # noqa: E402
from openlamp.runtime.zenoh_access import (  # noqa: E402
    LinkSecurity,
    TlsFiles,
    UserPassword,
    access_control,
    apply_security,
    check_config,
    describe,
    endpoints,
    identity_field,
    read_credentials,
)
from openlamp.runtime.zenoh_router import free_local_port  # noqa: E402

# ---- certificates ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pki:
    """The files of a test's certificates."""

    ca: Path
    other_ca: Path
    base: tuple[Path, Path]
    robot: tuple[Path, Path]
    stranger: tuple[Path, Path]


def _name(common_name: str) -> Any:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _validity(builder: Any) -> Any:
    now = datetime.datetime.now(datetime.UTC)
    return builder.not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(
        now + datetime.timedelta(days=2)
    )


def _ca(common_name: str) -> tuple[Any, Any]:
    key = ec.generate_private_key(ec.SECP256R1())
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(_name(common_name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
    )
    return key, _validity(builder).sign(key, hashes.SHA256())


def _leaf(common_name: str, ca_key: Any, ca_cert: Any) -> tuple[Any, Any]:
    key = ec.generate_private_key(ec.SECP256R1())
    names = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
    )
    return key, _validity(builder).sign(ca_key, hashes.SHA256())


def _write_cert(path: Path, cert: Any) -> Path:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return path


def _write_key(path: Path, key: Any, password: bytes | None = None) -> Path:
    encryption = (
        serialization.NoEncryption() if password is None else serialization.BestAvailableEncryption(password)
    )
    path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, encryption)
    )
    path.chmod(0o600)
    return path


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    folder = tmp_path_factory.mktemp("pki")
    ca_key, ca_cert = _ca("openlamp test CA")
    other_key, other_cert = _ca("someone else's CA")
    pairs = {}
    for name, (issuer_key, issuer_cert) in {
        "base": (ca_key, ca_cert),
        "robot": (ca_key, ca_cert),
        "stranger": (other_key, other_cert),
    }.items():
        key, cert = _leaf(name, issuer_key, issuer_cert)
        pairs[name] = (_write_cert(folder / f"{name}.pem", cert), _write_key(folder / f"{name}-key.pem", key))
    return Pki(
        ca=_write_cert(folder / "ca.pem", ca_cert),
        other_ca=_write_cert(folder / "other-ca.pem", other_cert),
        base=pairs["base"],
        robot=pairs["robot"],
        stranger=pairs["stranger"],
    )


def _tls(pki: Pki, pair: tuple[Path, Path] | None, mutual: bool = True) -> LinkSecurity:
    cert, key = pair if pair is not None else (None, None)
    return LinkSecurity(tls=TlsFiles(ca=pki.ca, certificate=cert, private_key=key, mutual=mutual))


# ---- configs and sessions -------------------------------------------------------------------------


def session_config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None) -> Any:
    """A zenoh.Config as the live processes build one: a mode, endpoints, no multicast scouting."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def secured(mode: str, security: LinkSecurity | None, **where: list[str]) -> Any:
    config = session_config(mode, **where)
    apply_security(config, security)
    return config


def raw(config: Any, values: dict[str, Any]) -> Any:
    """An intruder's config: keys written straight into zenoh, past every check of ours."""
    config.insert_json5("scouting/delay", "0")  # a peer opens at once instead of scouting 500 ms first
    for key, value in values.items():
        config.insert_json5(key, json.dumps(value))
    return config


class Inbox:
    """What a subscriber received, thread-safe (zenoh calls back in its own threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[bytes] = []

    def __call__(self, sample: Any) -> None:
        with self._lock:
            self.items.append(bytes(sample.payload.to_bytes()))

    def starting(self, prefix: bytes) -> list[bytes]:
        with self._lock:
            return [item for item in self.items if item.startswith(prefix)]


@pytest.fixture
def sessions() -> Iterator[list[Any]]:
    """Every session a test opens, closed at its end whatever happens."""
    opened: list[Any] = []
    yield opened
    for session in reversed(opened):
        session.close()


def open_session(opened: list[Any], config: Any) -> Any:
    session = zenoh.open(config)
    opened.append(session)
    return session


def wait_for(condition: Callable[[], bool], seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def publish_until(publishers: dict[bytes, Any], done: Callable[[], bool], seconds: float) -> None:
    """Every publisher puts a numbered message every 50 ms until ``done()`` or the time is up."""
    deadline = time.monotonic() + seconds
    number = 0
    while time.monotonic() < deadline and not done():
        for label, publisher in publishers.items():
            publisher.put(label + b" %d" % number)
        number += 1
        time.sleep(0.05)


def refused(config: Any) -> float:
    """Seconds a client took to give up on a link that refuses it (fails the test if it was let in)."""
    start = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(config).close()
    return time.monotonic() - start


STREAM = "openlamp/a/stream"
ACK = "openlamp/a/ack"


# ---- the security file and the checks -------------------------------------------------------------


def test_a_security_file_loads_with_its_paths_taken_from_its_folder(tmp_path: Path) -> None:
    (tmp_path / "robot.yaml").write_text(
        "# robot a\ntls:\n  ca: tls/ca.pem\n  certificate: tls/a.pem\n  private_key: tls/a-key.pem\n"
        "auth:\n  credentials: /etc/openlamp/a.credentials\n"
    )
    security = LinkSecurity.load(tmp_path / "robot.yaml")
    assert security.tls is not None and security.auth is not None
    assert security.tls.ca == tmp_path / "tls" / "ca.pem"
    assert security.tls.private_key == tmp_path / "tls" / "a-key.pem"
    assert security.tls.mutual and security.tls.verify_name
    assert security.auth.credentials == Path("/etc/openlamp/a.credentials")
    assert describe(security) == "mutual TLS + user/password"
    (tmp_path / "empty.yaml").write_text("")
    assert describe(LinkSecurity.load(tmp_path / "empty.yaml")) == "no access control"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("tls:\n  ca: ca.pem\n  certifcate: a.pem\n", "certifcate"),
        ("tls:\n  ca: ca.pem\n  certificate: a.pem\n", "both certificate and private_key"),
        ("auth: {}\n", "credentials .to connect., dictionary"),
        ("tls: [\n", "not valid YAML"),
        ("- tls\n", "does not hold a mapping"),
    ],
)
def test_a_bad_security_file_is_one_line_naming_what_to_fix(tmp_path: Path, text: str, match: str) -> None:
    (tmp_path / "security.yaml").write_text(text)
    with pytest.raises(ConfigError, match=match) as err:
        LinkSecurity.load(tmp_path / "security.yaml")
    assert "\n" not in str(err.value)


def test_a_missing_security_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read the security file"):
        LinkSecurity.load(tmp_path / "nope.yaml")


def test_a_tls_endpoint_without_certificates_is_refused_before_zenoh_opens() -> None:
    with pytest.raises(ConfigError, match=r"tls/127.0.0.1:7447 needs transport/link/tls/listen_certificate"):
        apply_security(session_config("peer", listen=["tls/127.0.0.1:7447"]), None)
    with pytest.raises(ConfigError, match=r"tls/127.0.0.1:7447 needs transport/link/tls/root_ca_certificate"):
        apply_security(session_config("client", connect=["tls/127.0.0.1:7447"]), None)


def test_a_robot_without_its_own_pair_cannot_ask_for_mutual_tls(pki: Pki) -> None:
    config = session_config("client", connect=["tls/127.0.0.1:7447"])
    with pytest.raises(ConfigError, match="needs transport/link/tls/connect_certificate"):
        apply_security(config, _tls(pki, None))


def test_a_plain_endpoint_next_to_tls_is_refused(pki: Pki) -> None:
    with pytest.raises(ConfigError, match=r"tcp/0.0.0.0:7447 is not a tls/ endpoint.*use tls/0.0.0.0:7447"):
        apply_security(session_config("peer", listen=["tcp/0.0.0.0:7447"]), _tls(pki, pki.base))
    # A peer given no listen endpoint listens on zenoh's default tcp/[::]:0: open to anyone.
    config = session_config("peer", connect=["tls/127.0.0.1:7447"])
    assert endpoints(config, "listen") == ["tcp/[::]:0"]
    with pytest.raises(ConfigError, match=r"tcp/\[::\]:0 is not a tls/ endpoint"):
        apply_security(config, _tls(pki, pki.robot))


def test_missing_or_wrong_files_are_named(pki: Pki, tmp_path: Path) -> None:
    listen = {"listen": ["tls/127.0.0.1:7447"]}
    gone = LinkSecurity(tls=TlsFiles(ca=pki.ca, certificate=tmp_path / "gone.pem", private_key=pki.base[1]))
    with pytest.raises(ConfigError, match=r"listen_certificate: the file .*gone.pem does not exist"):
        apply_security(session_config("peer", **listen), gone)
    swapped = LinkSecurity(tls=TlsFiles(ca=pki.ca, certificate=pki.base[1], private_key=pki.base[0]))
    with pytest.raises(ConfigError, match="holds no PEM BEGIN CERTIFICATE block"):
        apply_security(session_config("peer", **listen), swapped)


def test_an_encrypted_key_is_refused_and_a_world_readable_one_is_a_warning(pki: Pki, tmp_path: Path) -> None:
    key = _write_key(tmp_path / "locked.pem", ec.generate_private_key(ec.SECP256R1()), b"passphrase")
    locked = LinkSecurity(tls=TlsFiles(ca=pki.ca, certificate=pki.base[0], private_key=key))
    with pytest.raises(ConfigError, match="encrypted and zenoh reads no passphrase"):
        apply_security(session_config("peer", listen=["tls/127.0.0.1:7447"]), locked)
    open_key = tmp_path / "open-key.pem"
    open_key.write_bytes(pki.base[1].read_bytes())
    open_key.chmod(0o644)
    security = LinkSecurity(tls=TlsFiles(ca=pki.ca, certificate=pki.base[0], private_key=open_key))
    warnings = apply_security(session_config("peer", listen=["tls/127.0.0.1:7447"]), security)
    assert warnings == [
        f"the private key {open_key} is readable by every user of this machine: chmod 600 {open_key}"
    ]


def test_the_keys_written_are_zenoh_1x_ones(pki: Pki) -> None:
    config = session_config("peer", listen=["tls/0.0.0.0:7447"])
    assert apply_security(config, _tls(pki, pki.base)) == []
    tls = json.loads(config.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(pki.ca)
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(pki.base[0])
    assert tls["listen_private_key"] == tls["connect_private_key"] == str(pki.base[1])
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert json.loads(config.get_json("transport/link/protocols")) == ["tls", "quic"]


def _secret(path: Path, text: str) -> Path:
    path.write_text(text)
    path.chmod(0o600)
    return path


def test_credentials_and_dictionary_files_are_checked_without_echoing_a_password(tmp_path: Path) -> None:
    assert read_credentials(_secret(tmp_path / "a.cred", "\n robot-a : pa:ss \n")) == ("robot-a", "pa:ss")
    with pytest.raises(ConfigError, match=r"exactly one line user:password \(2 found\)"):
        read_credentials(_secret(tmp_path / "two.cred", "a:b\nc:d\n"))
    with pytest.raises(ConfigError, match="a line without a colon"):
        read_credentials(_secret(tmp_path / "bare.cred", "hunter2\n"))
    with pytest.raises(ConfigError, match=r"credentials file .* does not exist"):
        read_credentials(tmp_path / "none.cred")
    bad = _secret(tmp_path / "users.txt", "robot-a:s3cret\nrobot-b:\n")
    config = session_config("peer", listen=["tcp/127.0.0.1:7447"])
    with pytest.raises(ConfigError, match=r"users.txt line 2: an empty user or password") as err:
        apply_security(config, LinkSecurity(auth=UserPassword(dictionary=bad)))
    assert "s3cret" not in str(err.value)


def test_user_password_roles_and_a_plain_link_warning(tmp_path: Path) -> None:
    users = _secret(tmp_path / "users.txt", "robot-a:s3cret\n")
    cred = _secret(tmp_path / "a.cred", "robot-a:s3cret\n")
    with pytest.raises(ConfigError, match="needs a dictionary"):
        apply_security(
            session_config("peer", listen=["tcp/127.0.0.1:7447"]),
            LinkSecurity(auth=UserPassword(credentials=cred)),
        )
    with pytest.raises(ConfigError, match="needs a credentials file"):
        apply_security(
            session_config("client", connect=["tcp/127.0.0.1:7447"]),
            LinkSecurity(auth=UserPassword(dictionary=users)),
        )
    config = session_config("client", connect=["tcp/127.0.0.1:7447"])
    users.chmod(0o644)
    warnings = apply_security(config, LinkSecurity(auth=UserPassword(credentials=cred, dictionary=users)))
    assert any("readable by every user" in w and "users.txt" in w for w in warnings)
    assert any(w.startswith("user/password over the plain link tcp/127.0.0.1:7447") for w in warnings)
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "robot-a"


def test_a_users_own_zenoh_config_file_passes_through_and_is_checked(pki: Pki, tmp_path: Path) -> None:
    own = tmp_path / "zenoh.json5"
    own.write_text(
        "// my own zenoh set-up\n{ transport: { link: { tls: {\n"
        f'  root_ca_certificate: "{pki.ca}", listen_certificate: "{pki.base[0]}",\n'
        f'  listen_private_key: "{pki.base[1]}", enable_mtls: true' + " } },\n"
        "  unicast: { max_sessions: 12 } } }\n"
    )
    config = zenoh.Config.from_file(str(own))
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", '["tls/127.0.0.1:7447"]')
    assert apply_security(config, None) == []
    assert json.loads(config.get_json("transport/unicast/max_sessions")) == 12
    assert check_config(config) == []
    broken = zenoh.Config.from_json5(
        '{ transport: { link: { tls: { listen_certificate: "/nowhere/cert.pem" } } } }'
    )
    broken.insert_json5("listen/endpoints", '["tls/127.0.0.1:7447"]')
    with pytest.raises(ConfigError, match="listen_private_key"):
        apply_security(broken, None)


# ---- real sessions on loopback --------------------------------------------------------------------


def test_base_and_robot_with_certificates_of_the_ca_exchange_messages_over_tls(
    pki: Pki, sessions: list[Any]
) -> None:
    endpoint = f"tls/127.0.0.1:{free_local_port()}"
    base = open_session(sessions, secured("peer", _tls(pki, pki.base), listen=[endpoint]))
    robot = open_session(sessions, secured("client", _tls(pki, pki.robot), connect=[endpoint]))
    at_base, at_robot = Inbox(), Inbox()
    subscribers = [base.declare_subscriber(STREAM, at_base), robot.declare_subscriber(ACK, at_robot)]
    stream, ack = robot.declare_publisher(STREAM), base.declare_publisher(ACK)
    publish_until({b"item": stream, b"ack": ack}, lambda: bool(at_base.items and at_robot.items), 10)
    assert at_base.starting(b"item") and at_robot.starting(b"ack")
    assert len(subscribers) == 2


def intruders(pki: Pki, endpoint: str) -> dict[str, dict[str, Any]]:
    """The ways a peer without the fleet's credentials may try the base's TLS endpoint."""
    port = endpoint.rpartition(":")[2]
    tls = "transport/link/tls"
    stranger = {
        f"{tls}/connect_certificate": str(pki.stranger[0]),
        f"{tls}/connect_private_key": str(pki.stranger[1]),
    }
    return {
        "no certificate": {f"{tls}/root_ca_certificate": str(pki.ca)},
        "no certificate, mTLS asked": {f"{tls}/root_ca_certificate": str(pki.ca), f"{tls}/enable_mtls": True},
        "a stranger's certificate": {
            f"{tls}/root_ca_certificate": str(pki.ca),
            f"{tls}/enable_mtls": True,
            **stranger,
        },
        "a stranger trusting its own CA": {
            f"{tls}/root_ca_certificate": str(pki.other_ca),
            f"{tls}/enable_mtls": True,
            **stranger,
        },
        "plain tcp to the tls port": {"connect/endpoints": [f"tcp/127.0.0.1:{port}"]},
    }


def test_a_peer_without_credentials_is_refused(pki: Pki, sessions: list[Any]) -> None:
    endpoint = f"tls/127.0.0.1:{free_local_port()}"
    base = open_session(sessions, secured("peer", _tls(pki, pki.base), listen=[endpoint]))
    inbox = Inbox()
    _subscriber = base.declare_subscriber("openlamp/**", inbox)
    ways = intruders(pki, endpoint)
    # As clients, zenoh.open itself fails: no session, nothing to publish with.
    for name, values in ways.items():
        refused(raw(session_config("client", connect=[endpoint]), values))
        assert not inbox.items, name
    # As peers, they keep retrying in the background and publish all along, while a robot of the fleet
    # publishes on the same base: the base hears the robot, never one of them.
    publishers = {}
    zids = {}
    for number, (name, values) in enumerate(ways.items()):
        config = raw(
            session_config("peer", listen=[f"tcp/127.0.0.1:{free_local_port()}"], connect=[endpoint]), values
        )
        intruder = open_session(sessions, config)
        zids[str(intruder.info.zid())] = name
        publishers[b"intruder%d" % number] = intruder.declare_publisher(f"openlamp/{number}/stream")
    robot = open_session(sessions, secured("client", _tls(pki, pki.robot), connect=[endpoint]))
    publishers[b"robot"] = robot.declare_publisher(STREAM)
    publish_until(publishers, lambda: len(inbox.starting(b"robot")) >= 20, 10)
    time.sleep(1.5)  # the intruders' retries (zenoh waits 1 s, then 2 s, ...) get another try meanwhile
    assert len(inbox.starting(b"robot")) >= 20
    assert inbox.starting(b"intruder") == []
    assert not {str(zid) for zid in base.info.peers_zid()} & set(zids), (
        "an intruder became a peer of the base"
    )


@pytest.mark.parametrize("over", ["tcp", "tls without mutual authentication"])
def test_with_user_password_a_wrong_password_delivers_nothing_and_the_right_one_does(
    pki: Pki, sessions: list[Any], tmp_path: Path, over: str
) -> None:
    users = _secret(tmp_path / "users.txt", "robot-a:correct horse\nrobot-b:battery staple\n")
    right = _secret(tmp_path / "right.cred", "robot-a:correct horse\n")
    wrong = _secret(tmp_path / "wrong.cred", "robot-a:battery staple\n")
    base_tls = robot_tls = None
    if over != "tcp":
        base_tls = TlsFiles(ca=pki.ca, certificate=pki.base[0], private_key=pki.base[1], mutual=False)
        robot_tls = TlsFiles(ca=pki.ca, mutual=False)
    scheme = "tcp" if base_tls is None else "tls"
    endpoint = f"{scheme}/127.0.0.1:{free_local_port()}"
    base_security = LinkSecurity(tls=base_tls, auth=UserPassword(dictionary=users))
    base = open_session(sessions, secured("peer", base_security, listen=[endpoint]))
    inbox = Inbox()
    _subscriber = base.declare_subscriber("openlamp/**", inbox)

    def robot(cred: Path | None) -> Any:
        auth = None if cred is None else UserPassword(credentials=cred)
        return secured("client", LinkSecurity(tls=robot_tls, auth=auth), connect=[endpoint])

    refused(robot(wrong))
    refused(robot(None))
    # A peer keeps retrying with its wrong password and publishes all along, beside a robot with the
    # right one.
    liar_values = {
        "transport/auth/usrpwd/user": "robot-a",
        "transport/auth/usrpwd/password": "battery staple",
    }
    if robot_tls is not None:
        liar_values["transport/link/tls/root_ca_certificate"] = str(pki.ca)
    liar_config = session_config("peer", listen=[f"tcp/127.0.0.1:{free_local_port()}"], connect=[endpoint])
    liar = open_session(sessions, raw(liar_config, liar_values))
    good = open_session(sessions, robot(right))
    publishers = {b"wrong": liar.declare_publisher(STREAM), b"right": good.declare_publisher(STREAM)}
    publish_until(publishers, lambda: len(inbox.starting(b"right")) >= 20, 10)
    time.sleep(1.5)  # the liar's retries get another try meanwhile
    assert len(inbox.starting(b"right")) >= 20
    assert inbox.starting(b"wrong") == []


def test_a_refused_connection_gives_up_within_a_second(pki: Pki, sessions: list[Any], tmp_path: Path) -> None:
    endpoint = f"tls/127.0.0.1:{free_local_port()}"
    open_session(sessions, secured("peer", _tls(pki, pki.base), listen=[endpoint]))
    ways = intruders(pki, endpoint)
    times = {
        name: [refused(raw(session_config("client", connect=[endpoint]), values)) for _ in range(3)]
        for name, values in ways.items()
    }
    for name, seconds in times.items():
        median, worst = statistics.median(seconds) * 1000, max(seconds) * 1000
        print(f"refused ({name}): median {median:.0f} ms, max {worst:.0f} ms")
    assert max(max(seconds) for seconds in times.values()) < 1.0


# ---- the examples of docs/live_security.md --------------------------------------------------------

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "zenoh"


def test_the_example_security_files_load_and_the_own_zenoh_config_parses() -> None:
    mtls = LinkSecurity.load(EXAMPLES / "mtls.yaml")
    assert mtls.tls is not None and mtls.tls.mutual and mtls.auth is None
    assert mtls.tls.private_key == EXAMPLES / "tls" / "node-key.pem"
    base = LinkSecurity.load(EXAMPLES / "base_tls_password.yaml")
    robot = LinkSecurity.load(EXAMPLES / "robot_tls_password.yaml")
    assert base.auth is not None and base.auth.dictionary == EXAMPLES / "users.txt"
    assert robot.auth is not None and robot.auth.credentials == EXAMPLES / "robot.credentials"
    assert robot.tls is not None and robot.tls.certificate is None and not robot.tls.mutual
    config = zenoh.Config.from_file(str(EXAMPLES / "zenoh_own.json5"))
    config.insert_json5("listen/endpoints", '["tls/0.0.0.0:7447"]')
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    with pytest.raises(ConfigError, match=r"/etc/openlamp/tls/"):  # its files are not on this machine
        apply_security(config, None)


def test_the_example_passwords_are_refused_as_they_are(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="placeholder password"):
        read_credentials(EXAMPLES / "robot.credentials.example")
    config = session_config("peer", listen=["tcp/127.0.0.1:7447"])
    dictionary = UserPassword(dictionary=EXAMPLES / "users.txt.example")
    with pytest.raises(ConfigError, match=r"users.txt.example line 1: the example's placeholder password"):
        apply_security(config, LinkSecurity(auth=dictionary))


def _install(tmp_path: Path, node: str, certificates: Path, example: str) -> Path:
    """A node's /etc/openlamp as the docs lay it out: the example as security.yaml, its tls/ folder."""
    etc = tmp_path / f"etc-{node}"
    (etc / "tls").mkdir(parents=True)
    for name in ("ca.pem", "node.pem", "node-key.pem"):
        if (certificates / node / name).exists():
            (etc / "tls" / name).write_bytes((certificates / node / name).read_bytes())
            (etc / "tls" / name).chmod(0o600)
    (etc / "security.yaml").write_text((EXAMPLES / example).read_text())
    return etc / "security.yaml"


def _make_certificates(out: Path, *nodes: str) -> None:
    result = subprocess.run(
        ["sh", str(EXAMPLES / "make_certificates.sh"), str(out), "IP:127.0.0.1", *nodes],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="the docs' script needs openssl on the machine")
def test_the_docs_script_and_the_mtls_example_make_a_working_fleet(
    tmp_path: Path, sessions: list[Any]
) -> None:
    _make_certificates(tmp_path / "fleet", "base", "a")
    _make_certificates(tmp_path / "elsewhere", "base", "intruder")  # another fleet: another CA
    assert (tmp_path / "fleet" / "a" / "node-key.pem").stat().st_mode & 0o077 == 0
    endpoint = f"tls/127.0.0.1:{free_local_port()}"
    base_file = _install(tmp_path, "base", tmp_path / "fleet", "mtls.yaml")
    base = open_session(sessions, secured("peer", LinkSecurity.load(base_file), listen=[endpoint]))
    inbox = Inbox()
    _subscriber = base.declare_subscriber(STREAM, inbox)
    robot_file = _install(tmp_path, "a", tmp_path / "fleet", "mtls.yaml")
    robot = open_session(sessions, secured("client", LinkSecurity.load(robot_file), connect=[endpoint]))
    publish_until({b"a": robot.declare_publisher(STREAM)}, lambda: bool(inbox.items), 10)
    assert inbox.starting(b"a")
    intruder_file = _install(tmp_path / "x", "intruder", tmp_path / "elsewhere", "mtls.yaml")
    refused(secured("client", LinkSecurity.load(intruder_file), connect=[endpoint]))


def test_the_tls_and_password_examples_make_a_working_fleet(
    pki: Pki, tmp_path: Path, sessions: list[Any]
) -> None:
    certificates = tmp_path / "certs"
    for node, pair in {"base": pki.base, "a": None}.items():
        (certificates / node).mkdir(parents=True)
        (certificates / node / "ca.pem").write_bytes(pki.ca.read_bytes())
        if pair is not None:
            (certificates / node / "node.pem").write_bytes(pair[0].read_bytes())
            (certificates / node / "node-key.pem").write_bytes(pair[1].read_bytes())
    base_file = _install(tmp_path, "base", certificates, "base_tls_password.yaml")
    _secret(base_file.parent / "users.txt", "a:9q4IUz0cEe0hN6m2r6yTn4bQ\n")
    robot_file = _install(tmp_path, "a", certificates, "robot_tls_password.yaml")
    _secret(robot_file.parent / "robot.credentials", "a:9q4IUz0cEe0hN6m2r6yTn4bQ\n")
    endpoint = f"tls/127.0.0.1:{free_local_port()}"
    base = open_session(sessions, secured("peer", LinkSecurity.load(base_file), listen=[endpoint]))
    inbox = Inbox()
    _subscriber = base.declare_subscriber(STREAM, inbox)
    robot = open_session(sessions, secured("client", LinkSecurity.load(robot_file), connect=[endpoint]))
    publish_until({b"a": robot.declare_publisher(STREAM)}, lambda: bool(inbox.items), 10)
    assert inbox.starting(b"a")
    _secret(robot_file.parent / "robot.credentials", "a:not-the-password\n")
    refused(secured("client", LinkSecurity.load(robot_file), connect=[endpoint]))


# ---- access control at the base: each robot's keys from its own certificate only -----------------


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A security file for the base, robots alpha and bravo and an operator, certificates of one CA
    named after them (the base's file names the operator)."""
    folder = tmp_path_factory.mktemp("fleet")
    ca_key, ca_cert = _ca("openlamp fleet CA")
    ca = _write_cert(folder / "ca.pem", ca_cert)
    files = {}
    for name in ("base", "alpha", "bravo", "operator", "router"):
        key, cert = _leaf(name, ca_key, ca_cert)
        pem, key_pem = _write_cert(folder / f"{name}.pem", cert), _write_key(folder / f"{name}-key.pem", key)
        files[name] = folder / f"{name}.yaml"
        files[name].write_text(
            f"tls:\n  ca: {ca}\n  certificate: {pem}\n  private_key: {key_pem}\noperators: [operator]\n"
            + ("relays: [router]\n" if name == "base" else "")
        )
    return files


def test_the_base_s_access_control_gives_each_robot_its_own_keys_only() -> None:
    acl = access_control(["alpha", "bravo"], ["operator"])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    granted = {
        subject: sorted(key for rule_id in policy["rules"] for key in rules[rule_id]["key_exprs"])
        for policy in acl["policies"]
        for subject in policy["subjects"]
        if all(rules[r]["flows"] == ["ingress"] and rules[r]["messages"] == ["put"] for r in policy["rules"])
    }
    assert granted == {
        "peer alpha": ["openlamp/alpha/**"],
        "peer bravo": ["openlamp/bravo/**"],
        "peer operator": ["openlamp/operator", "openlamp/snapshot"],
    }
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]}["peer alpha"] == ["alpha"]
    assert access_control(["alpha"], field="usernames")["subjects"] == [
        {"id": "peer alpha", "usernames": ["alpha"]}
    ]
    for bad in ([], ["al/pha"], ["*"]):
        with pytest.raises(ConfigError, match="access control"):
            access_control(bad)


def test_the_access_control_goes_in_only_where_peers_can_be_told_apart(
    fleet: dict[str, Path], tmp_path: Path
) -> None:
    listen = {"listen": ["tls/127.0.0.1:7447"]}
    config = session_config("peer", **listen)
    assert apply_security(config, fleet["base"], robots=["alpha"]) == []
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    config = session_config("peer", **listen)
    apply_security(config, fleet["base"])  # a robot's or an operator's link: no rules of the base
    assert not json.loads(config.get_json("access_control/enabled"))
    one_way = LinkSecurity.load(fleet["base"])
    one_way = one_way.model_copy(update={"tls": one_way.tls.model_copy(update={"mutual": False})})  # type: ignore[union-attr]
    config = session_config("peer", **listen)
    warnings = apply_security(config, one_way, robots=["alpha"])
    assert any("any peer with access may publish as any robot" in w for w in warnings)
    assert not json.loads(config.get_json("access_control/enabled"))
    config = session_config("peer", listen=["tcp/127.0.0.1:7447"])
    assert apply_security(config, None, robots=["alpha"]) == [] and not json.loads(
        config.get_json("access_control/enabled")
    )
    own = tmp_path / "own.json5"
    own.write_text('{ access_control: { enabled: true, default_permission: "allow" } }')
    config = raw(zenoh.Config.from_file(str(own)), {"mode": "peer", "listen/endpoints": listen["listen"]})
    warnings = apply_security(config, fleet["base"], robots=["alpha"])
    assert any("its own access_control" in w for w in warnings)
    assert json.loads(config.get_json("access_control/default_permission")) == "allow"
    assert identity_field(LinkSecurity(auth=UserPassword(dictionary=tmp_path / "users.txt"))) == "usernames"
    no_relays = LinkSecurity.load(fleet["alpha"])  # names the operator but no relays
    config = session_config("peer", listen=listen["listen"], connect=["tls/127.0.0.1:7448"])
    warnings = apply_security(config, no_relays, robots=["alpha"])
    assert any("names no relays" in w and "tls/127.0.0.1:7448" in w for w in warnings)
    config = session_config("peer", listen=listen["listen"], connect=["tls/127.0.0.1:7448"])
    assert apply_security(config, fleet["base"], robots=["alpha"]) == []  # the base's file names its router


def _base_status(link: Any, seconds: float = 15) -> dict[str, Any]:
    """The base's next status (published every second), after those already queued."""
    from openlamp.io import wire
    from openlamp.runtime.zenoh_link import STATUS_KEY

    while link.receive() is not None:
        pass
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        got = link.receive(0.5)
        if got is not None and got[0] == STATUS_KEY:
            return wire.decode(got[1]).body  # type: ignore[no-any-return]
    raise AssertionError("no status from the base")


def test_a_robot_s_certificate_cannot_publish_as_another_robot_or_the_operator(
    fleet: dict[str, Path], lamp_base: Callable[..., Any], tmp_path: Path
) -> None:

    import gtsam
    import numpy as np

    from openlamp.core.graph import IncrementalGraph, Node
    from openlamp.core.keys import make_key
    from openlamp.core.messages import GraphUpdate, OperatorCommand
    from openlamp.io import wire
    from openlamp.runtime.zenoh_link import OPERATOR_KEY, STATUS_KEY, ZenohLink, ack_key, stream_key

    def update(robot: str, prefix: str) -> bytes:
        node = Node(make_key(prefix, 0), gtsam.Pose3(gtsam.Rot3(), np.zeros(3)), 5.0)
        return wire.encode(GraphUpdate(robot, 5.0, IncrementalGraph(0, 1, (node,), ())), robot, 1)

    endpoint = f"tls/127.0.0.1:{free_local_port()}"
    args = ["--listen", endpoint, "-o", str(tmp_path / "out"), "--workers", "0", "--robots", "alpha,bravo"]
    with (
        lamp_base([*args, "--security", str(fleet["base"])], tmp_path / "base.log", 120),
        ZenohLink("alpha", connect=[endpoint], security=fleet["alpha"]) as alpha,
        ZenohLink("operator", connect=[endpoint], security=fleet["operator"]) as operator,
    ):
        alpha.subscribe(ack_key("alpha"))
        alpha.subscribe(STATUS_KEY)
        assert wait_for(lambda: alpha.alive("base") and operator.alive("base"), 60), (
            tmp_path / "base.log"
        ).read_text()
        ignore = OperatorCommand(1.0, "ignore_robot", robot="bravo")

        def acked() -> bool:
            alpha.publish(stream_key("alpha"), update("alpha", "a"))  # its own stream
            alpha.publish(stream_key("bravo"), update("bravo", "b"))  # posing as bravo
            alpha.publish(OPERATOR_KEY, wire.encode(ignore, ""))  # posing as the operator
            got = alpha.receive(0.2)
            while got is not None:
                if got[0] == ack_key("alpha") and wire.decode(got[1]).body.upto == 1:  # type: ignore[union-attr]
                    return True
                got = alpha.receive()
            return False

        assert wait_for(acked, 30), (tmp_path / "base.log").read_text()
        for _ in range(10):  # more of both after alpha's own item was taken
            alpha.publish(stream_key("bravo"), update("bravo", "b"))
            alpha.publish(OPERATOR_KEY, wire.encode(ignore, ""))
            time.sleep(0.05)
        status = _base_status(alpha)
        assert set(status["robots"]) == {"alpha"} and status["robots"]["alpha"]["acked"] == 1
        assert status["refused"] == {} and status["operator_commands"] == 0  # nothing reached the intake
        command = OperatorCommand(2.0, "ignore_robot", robot="bravo")
        assert wait_for(
            lambda: (
                operator.publish(OPERATOR_KEY, wire.encode(command, "")) is None
                and _base_status(alpha, 2)["operator_commands"] == 1
            ),
            30,
        )


def test_behind_a_router_with_the_example_s_rules_a_robot_still_publishes_only_as_itself(
    fleet: dict[str, Path], sessions: list[Any]
) -> None:
    from openlamp.runtime.zenoh_link import ZenohLink

    text = (EXAMPLES / "router_access_control.json5").read_text()
    example = json.loads(text[text.index("{") :])["access_control"]
    # The example is what the code makes.
    assert example == access_control(["a", "b", "c"], ["operator"], ["base"])
    at_router = f"tls/127.0.0.1:{free_local_port()}"
    config = secured("router", LinkSecurity.load(fleet["router"]), listen=[at_router])
    config.insert_json5(
        "access_control", json.dumps(access_control(["alpha", "bravo"], ["operator"], ["base"]))
    )
    open_session(sessions, config)
    listen = [f"tls/127.0.0.1:{free_local_port()}"]
    with (
        ZenohLink("base", listen, [at_router], security=fleet["base"], robots=["alpha", "bravo"]) as base,
        ZenohLink("alpha", connect=[at_router], security=fleet["alpha"]) as alpha,
    ):
        base.subscribe("openlamp/*/stream")
        assert wait_for(lambda: alpha.alive("base"), 20)
        assert_heard_only_as_itself(base, alpha)


def test_with_user_names_a_robot_publishes_only_as_itself(tmp_path: Path) -> None:
    from openlamp.runtime.zenoh_link import ZenohLink

    users = tmp_path / "users.txt"
    users.write_text("alpha:alpha-pass-8f3k2\nbravo:bravo-pass-2k9x7\n")
    credentials = tmp_path / "alpha.credentials"
    credentials.write_text("alpha:alpha-pass-8f3k2\n")
    for path in (users, credentials):
        path.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{free_local_port()}"
    base_security = LinkSecurity(auth=UserPassword(dictionary=users))
    with (
        ZenohLink("base", listen=[endpoint], security=base_security, robots=["alpha", "bravo"]) as base,
        ZenohLink(
            "alpha", connect=[endpoint], security=LinkSecurity(auth=UserPassword(credentials=credentials))
        ) as alpha,
    ):
        base.subscribe("openlamp/*/stream")
        assert wait_for(lambda: alpha.alive("base"), 20)
        assert_heard_only_as_itself(base, alpha)


def assert_heard_only_as_itself(base: Any, alpha: Any) -> None:
    """Alpha publishes on its own stream and on bravo's: the base hears its own items only."""
    heard: list[tuple[str, bytes]] = []

    def heard_enough() -> bool:
        alpha.publish("openlamp/alpha/stream", b"alpha's own")
        alpha.publish("openlamp/bravo/stream", b"as bravo")
        while (got := base.receive()) is not None:
            heard.append(got)
        return len(heard) >= 10

    assert wait_for(heard_enough, 20)
    assert set(heard) == {("openlamp/alpha/stream", b"alpha's own")}
