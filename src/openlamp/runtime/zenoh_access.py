"""Who may join the Zenoh link: TLS with mutual authentication, user/password, checked before a session opens.

A ``LinkSecurity`` says what a process proves and what it asks of its peers: a CA, this node's
certificate and key (TLS, mutual by default), and/or user/password (this process's credentials to
connect, the dictionary of those it accepts). It is loaded from a small YAML file (``--security``)
or built in Python, and ``apply_security`` writes it into the ``zenoh.Config`` the link built (over
the user's own ``--zenoh-config`` file, if any) and then checks the merged configuration against the
endpoints it will use: a tls/ endpoint without certificates, a missing or malformed file, a plain tcp/
endpoint next to a TLS set-up (a peer could reach the process without a certificate) are one-line
``ConfigError``s; a private key anyone may read, or user/password over a plain link, are warnings.
Zenoh itself then refuses a peer without credentials during the handshake, before any sample flows.

Credentials say who may join, not what a member may say: on a shared CA any robot's certificate
could publish as another robot. So the base's session also gets Zenoh's access control
(``access_control``, built from the robots the base takes and the security file's ``operators``
and ``relays``): it takes puts on ``openlamp/NAME/**`` only from the peer whose certificate's common
name (mutual TLS) or user name (user/password) is NAME, operator commands and snapshot requests only
from an operator, and nothing from anyone else; the rest is denied at the link, before it reaches
the process.

The keys written are zenoh 1.x's (checked on 1.10.2): ``transport/link/tls/{root_ca_certificate,
listen_certificate, listen_private_key, connect_certificate, connect_private_key, enable_mtls,
verify_name_on_connect}`` and ``transport/auth/usrpwd/{user, password, dictionary_file}`` (zenoh 0.x
named them ``server_*``/``client_*``/``client_auth``). zenoh is imported only inside functions.
"""

from __future__ import annotations

import json
import logging
import stat
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, model_validator

from openlamp.errors import ConfigError, DataError
from openlamp.io.files import load_yaml, validated

log = logging.getLogger(__name__)

TLS = "transport/link/tls"
USRPWD = "transport/auth/usrpwd"
# quic/ carries TLS too and reads the same transport/link/tls keys.
SECURE_PROTOCOLS = ("tls", "quic")
# What the passwords of examples/zenoh/ say, so that a copied example never becomes a real password.
PLACEHOLDER = "REPLACE-with"


class TlsFiles(BaseModel):
    """TLS for this process: the CA every node's certificate is signed by, this node's certificate and key."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ca: Path
    """The CA certificate (PEM) that signed the base's and every robot's certificate."""
    certificate: Path | None = None
    """This node's certificate (PEM), signed by ``ca``; needed to listen, and to connect when mutual."""
    private_key: Path | None = None
    """This node's private key (PEM, unencrypted: zenoh reads no passphrase); readable by its user only."""
    mutual: bool = True
    """Mutual authentication: each side shows a certificate of ``ca`` (else only the listener does)."""
    verify_name: bool = True
    """A connecting process checks that the listener's certificate names the host or IP it dialled."""

    @model_validator(mode="after")
    def _pair(self) -> TlsFiles:
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("give both certificate and private_key, or neither")
        return self


class UserPassword(BaseModel):
    """Zenoh's user/password authentication: this process's own credentials and those it accepts."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    credentials: Path | None = None
    """A file holding one line ``user:password``: what this process proves when it connects."""
    dictionary: Path | None = None
    """A file of ``user:password`` lines: who may connect to this process when it listens."""

    @model_validator(mode="after")
    def _some(self) -> UserPassword:
        if self.credentials is None and self.dictionary is None:
            raise ValueError("give credentials (to connect), dictionary (to listen) or both")
        return self


class LinkSecurity(BaseModel):
    """The security of one process's Zenoh link: TLS, user/password, both, or none (``LinkSecurity()``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    tls: TlsFiles | None = None
    auth: UserPassword | None = None
    operators: tuple[str, ...] = ()
    """Who may send the base operator commands and snapshot requests: certificate common names
    (mutual TLS) or user names (user/password alone). Read by the base only."""
    relays: tuple[str, ...] = ()
    """Routers between robots and base (their common or user names): the base takes every put they
    forward, so each must enforce the per-robot rule itself (docs/live_security.md)."""

    @classmethod
    def load(cls, path: str | Path) -> LinkSecurity:
        """Read a security file (YAML; JSON is YAML too); relative paths are taken from the file's folder."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as err:
            raise ConfigError(f"cannot read the security file {path}: {err.strerror or err}") from None
        try:
            data = load_yaml(str(path), text)
            security = validated(cls, {} if data is None else data, str(path))
        except DataError as err:
            raise ConfigError(str(err)) from None
        return security.relative_to(path.parent)

    def relative_to(self, folder: Path) -> LinkSecurity:
        """The same security with every relative path taken from ``folder`` (made absolute)."""

        def fix(value: Path | None) -> Path | None:
            return None if value is None else (folder / value.expanduser()).absolute()

        tls = self.tls and self.tls.model_copy(
            update={name: fix(getattr(self.tls, name)) for name in ("ca", "certificate", "private_key")}
        )
        auth = self.auth and self.auth.model_copy(
            update={name: fix(getattr(self.auth, name)) for name in ("credentials", "dictionary")}
        )
        return self.model_copy(update={"tls": tls, "auth": auth})


def apply_security(
    config: Any, security: LinkSecurity | str | Path | None, robots: Sequence[str] | None = None
) -> list[str]:
    """Write ``security`` (or the security file it names) into the zenoh.Config ``config``; check the result.

    Call it last, once the mode and the endpoints are in ``config``: the checks read them back. With
    ``security`` None it writes nothing and still checks what a ``--zenoh-config`` file set up.
    ``robots`` (the base's): also the access control that takes each robot's keys only from its own
    credentials (``access_control``), when the security identifies peers. Raises ConfigError (one
    line) for what would leave the link open or make zenoh fail; returns the warnings, each also logged.
    """
    if security is not None and not isinstance(security, LinkSecurity):
        security = LinkSecurity.load(security)
    security = security or LinkSecurity()
    if security.tls is not None:
        _write_tls(config, security.tls)
    if security.auth is not None:
        _write_auth(config, security.auth)
    warnings = check_config(config, security)
    if robots is not None:
        warnings += _write_access(config, security, robots)
    for warning in warnings:
        log.warning("%s", warning)
    return warnings


def _insert(config: Any, key: str, value: Any) -> None:
    """One key into the zenoh.Config; zenoh's refusal (an unknown key) as a ConfigError."""
    import zenoh

    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as err:
        raise ConfigError(f"zenoh refused {key}: {err}") from None


def _write_tls(config: Any, tls: TlsFiles) -> None:
    """The TLS keys: this node's pair for both sides of a link (it may listen and connect)."""
    _insert(config, f"{TLS}/root_ca_certificate", str(tls.ca))
    if tls.certificate is not None and tls.private_key is not None:
        for side in ("listen", "connect"):
            _insert(config, f"{TLS}/{side}_certificate", str(tls.certificate))
            _insert(config, f"{TLS}/{side}_private_key", str(tls.private_key))
    _insert(config, f"{TLS}/enable_mtls", tls.mutual)
    _insert(config, f"{TLS}/verify_name_on_connect", tls.verify_name)
    # Only encrypted links, whatever a gossiped locator or a --zenoh-config file offers.
    _insert(config, "transport/link/protocols", list(SECURE_PROTOCOLS))


def _write_auth(config: Any, auth: UserPassword) -> None:
    """The user/password keys; the password is read from its file here and lives in memory only."""
    if auth.credentials is not None:
        user, password = read_credentials(auth.credentials)
        _insert(config, f"{USRPWD}/user", user)
        _insert(config, f"{USRPWD}/password", password)
    if auth.dictionary is not None:
        _insert(config, f"{USRPWD}/dictionary_file", str(auth.dictionary))


def identity_field(security: LinkSecurity) -> str | None:
    """How the base tells its peers apart: ``cert_common_names`` with mutual TLS, ``usernames`` with a
    user/password dictionary alone, None when it cannot (no credentials, or TLS without mutual)."""
    if security.tls is not None and security.tls.mutual:
        return "cert_common_names"
    if security.auth is not None and security.auth.dictionary is not None:
        return "usernames"
    return None


def access_control(
    robots: Sequence[str],
    operators: Sequence[str] = (),
    relays: Sequence[str] = (),
    field: str = "cert_common_names",
) -> dict[str, Any]:
    """Zenoh's ``access_control`` for the base's session: everything denied but what each peer needs.

    Every named peer (robot, operator, relay) may declare subscribers and liveliness tokens and
    subscribers on ``openlamp/**`` and receive the base's puts (acks, status); robot NAME may put on
    ``openlamp/NAME/**`` only; an operator on the operator and snapshot keys; a relay anywhere under
    ``openlamp/``. ``field`` names the credential the names are (``identity_field``).
    """
    from openlamp.runtime.zenoh_link import OPERATOR_KEY, SNAPSHOT_KEY

    names = list(dict.fromkeys([*robots, *operators, *relays]))
    if not names:
        raise ConfigError("access control needs at least one robot, operator or relay name")
    for name in names:
        if not name or any(c in name for c in "/*$#?"):
            raise ConfigError(f"access control: {name!r} cannot be a robot's, operator's or relay's name")

    def rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
        return {
            "id": rule_id,
            "permission": "allow",
            "flows": [flow],
            "messages": messages,
            "key_exprs": keys,
        }

    declare = ["declare_subscriber", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
    rules = [
        rule("declarations in", "ingress", declare, ["openlamp/**"]),
        rule("declarations out", "egress", declare, ["openlamp/**"]),
        rule("base puts out", "egress", ["put"], ["openlamp/**"]),
        rule("operator puts", "ingress", ["put"], [OPERATOR_KEY, SNAPSHOT_KEY]),
        rule("relay puts", "ingress", ["put"], ["openlamp/**"]),
    ]
    subjects = [{"id": f"peer {name}", field: [name]} for name in names]
    policies = [
        {
            "rules": ["declarations in", "declarations out", "base puts out"],
            "subjects": [f"peer {n}" for n in names],
        }
    ]
    for name in dict.fromkeys(robots):
        rules.append(rule(f"robot {name} puts", "ingress", ["put"], [f"openlamp/{name}/**"]))
        policies.append({"rules": [f"robot {name} puts"], "subjects": [f"peer {name}"]})
    if operators:
        policies.append(
            {"rules": ["operator puts"], "subjects": [f"peer {n}" for n in dict.fromkeys(operators)]}
        )
    if relays:
        policies.append({"rules": ["relay puts"], "subjects": [f"peer {n}" for n in dict.fromkeys(relays)]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _write_access(config: Any, security: LinkSecurity, robots: Sequence[str]) -> list[str]:
    """The base's access control, unless the peers cannot be told apart or the user set up their own."""
    if _get(config, "access_control/enabled"):
        return [
            "the Zenoh configuration has its own access_control: openlamp's per-robot rules are not added"
        ]
    field = identity_field(security)
    if field is None:
        if security.tls is None and security.auth is None:
            return []  # no security at all: nothing to tell peers apart by (docs/live_security.md)
        return [
            "TLS without mutual authentication names no peer: any peer with access may publish as any robot"
        ]
    _insert(config, "access_control", access_control(robots, security.operators, security.relays, field))
    connect = endpoints(config, "connect")
    if connect and not security.relays:
        # What the base dials is most likely a router: every put it forwards would be dropped.
        return [
            f"the base connects to {connect[0]} and the security file names no relays: only robots and "
            "operators named may put on this link, so a router's forwarded items are dropped (name its "
            "certificate in relays)"
        ]
    return []


def read_credentials(path: Path) -> tuple[str, str]:
    """The (user, password) of a credentials file: one line ``user:password`` (split at the first colon)."""
    lines = [line.strip() for line in _read_secret(path, "credentials").splitlines() if line.strip()]
    if len(lines) != 1:
        raise ConfigError(
            f"credentials file {path}: write exactly one line user:password ({len(lines)} found)"
        )
    return _user_password(lines[0], f"credentials file {path}")


def _user_password(line: str, where: str) -> tuple[str, str]:
    """``user:password`` split as zenoh splits its dictionary (first colon, both trimmed, neither empty)."""
    user, colon, password = line.partition(":")
    if not colon:
        raise ConfigError(f"{where}: a line without a colon (write user:password)")
    if not user.strip() or not password.strip():
        raise ConfigError(f"{where}: an empty user or password (write user:password)")
    if PLACEHOLDER in password:
        raise ConfigError(f"{where}: the example's placeholder password (make one: openssl rand -base64 24)")
    return user.strip(), password.strip()


def check_dictionary(path: Path) -> int:
    """The number of users a dictionary file accepts; a line zenoh would refuse is a ConfigError."""
    count = 0
    for number, line in enumerate(_read_secret(path, "dictionary").splitlines(), start=1):
        if line.strip():
            _user_password(line.strip(), f"dictionary file {path} line {number}")
            count += 1
    if count == 0:
        raise ConfigError(f"dictionary file {path} names no user (write one user:password a line)")
    return count


def _read_secret(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"the {what} file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read the {what} file {path}: {err}") from None


# ---- checks of the merged zenoh.Config ----------------------------------------------------------


def _get(config: Any, key: str) -> Any:
    """A value of the zenoh.Config (None when unset)."""
    import zenoh

    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def endpoints(config: Any, section: str) -> list[str]:
    """The endpoints a process in this config's mode will use (``section``: "listen" or "connect").

    Zenoh accepts a list or one list per mode, and a peer with no listen endpoint given listens on
    ``tcp/[::]:0`` by default: what counts is what this mode gets.
    """
    value = _get(config, f"{section}/endpoints") or []
    if isinstance(value, dict):
        value = value.get(_get(config, "mode") or "peer", [])
    return [str(endpoint) for endpoint in value]


def protocol(endpoint: str) -> str:
    """The protocol of an endpoint (``tls/host:7447#iface=wlan0``: "tls")."""
    return endpoint.partition("/")[0].lower()


def check_config(config: Any, security: LinkSecurity | None = None) -> list[str]:
    """Check a zenoh.Config for what would leave the link open or fail at open; return the warnings.

    ``security`` is what the process asked for (it makes a plain endpoint next to TLS an error, and
    credentials a process needs for its role mandatory); the config's own values are what is checked,
    so a ``--zenoh-config`` file's TLS or user/password set-up is checked the same way.
    """
    security = security or LinkSecurity()
    listen, connect = endpoints(config, "listen"), endpoints(config, "connect")
    warnings: list[str] = []
    if security.tls is not None:
        _refuse_plain([*listen, *connect])
    secure_listen = [e for e in listen if protocol(e) in SECURE_PROTOCOLS]
    secure_connect = [e for e in connect if protocol(e) in SECURE_PROTOCOLS]
    if secure_listen or secure_connect:
        warnings += _check_tls(config, secure_listen, secure_connect)
    warnings += _check_auth(config, security, listen, connect)
    return warnings


def _refuse_plain(used: Iterable[str]) -> None:
    for endpoint in used:
        if protocol(endpoint) not in SECURE_PROTOCOLS:
            rest = endpoint.partition("/")[2]
            raise ConfigError(
                f"TLS is set up but {endpoint} is not a tls/ endpoint (a peer could join without a "
                f"certificate): use tls/{rest}"
            )


def _check_tls(config: Any, listen: list[str], connect: list[str]) -> list[str]:
    """The TLS values the secure endpoints need, and the files they name."""
    mutual = bool(_get(config, f"{TLS}/enable_mtls"))
    needed: list[tuple[str, str]] = []
    if listen:
        needed += [("listen_certificate", listen[0]), ("listen_private_key", listen[0])]
        if mutual:  # to check the certificates of those who connect
            needed.append(("root_ca_certificate", listen[0]))
    if connect:
        # Without a CA zenoh would trust the public web's CAs, never the ones of a private fleet.
        needed.append(("root_ca_certificate", connect[0]))
        if mutual:
            needed += [("connect_certificate", connect[0]), ("connect_private_key", connect[0])]
    warnings: list[str] = []
    values = {key: _get(config, f"{TLS}/{key}") for key, _ in needed}
    for key, endpoint in needed:  # every missing value before any file, to name what the set-up lacks
        if not values[key]:
            raise ConfigError(f"{endpoint} needs {TLS}/{key} (a security file's tls section sets it)")
    for key, value in values.items():
        warnings += _check_pem(Path(value), key)
    if listen and not mutual and not _get(config, f"{USRPWD}/dictionary_file"):
        warnings.append(
            f"TLS on {listen[0]} without mutual authentication or a user/password dictionary: "
            "any peer can connect (the link is only encrypted)"
        )
    return list(dict.fromkeys(warnings))


def _check_pem(path: Path, key: str) -> list[str]:
    """A PEM file zenoh can read: it exists and holds the right block; a private key nobody else reads."""
    want = "PRIVATE KEY-----" if key.endswith("private_key") else "-----BEGIN CERTIFICATE-----"
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise ConfigError(f"{key}: the file {path} does not exist") from None
    except OSError as err:
        raise ConfigError(f"{key}: cannot read {path}: {err.strerror or err}") from None
    if want not in text:
        raise ConfigError(f"{key}: {path} holds no PEM {want.strip('-')} block")
    if "ENCRYPTED PRIVATE KEY" in text or "Proc-Type: 4,ENCRYPTED" in text:
        raise ConfigError(
            f"{key}: {path} is encrypted and zenoh reads no passphrase (decrypt it, then chmod 600)"
        )
    if key.endswith("private_key") and mode & stat.S_IROTH:
        return [f"the private key {path} is readable by every user of this machine: chmod 600 {path}"]
    return []


def _check_auth(config: Any, security: LinkSecurity, listen: list[str], connect: list[str]) -> list[str]:
    """User/password: the halves a role needs, well-formed files, and a warning on a plain link."""
    user, password = _get(config, f"{USRPWD}/user"), _get(config, f"{USRPWD}/password")
    dictionary = _get(config, f"{USRPWD}/dictionary_file")
    if (user is None) != (password is None):
        raise ConfigError(f"{USRPWD}: give both user and password, or neither")
    if security.auth is not None:
        if listen and dictionary is None:
            raise ConfigError(
                f"listening on {listen[0]} with user/password needs a dictionary (who may connect)"
            )
        if connect and user is None:
            raise ConfigError(f"connecting to {connect[0]} with user/password needs a credentials file")
    secrets = (
        [] if security.auth is None or security.auth.credentials is None else [security.auth.credentials]
    )
    if dictionary:
        check_dictionary(Path(dictionary))
        secrets.append(Path(dictionary))
    warnings = [
        f"the user/password file {path} is readable by every user of this machine: chmod 600 {path}"
        for path in secrets
        if _world_readable(path)
    ]
    plain = [e for e in [*listen, *connect] if protocol(e) not in SECURE_PROTOCOLS]
    if (user is not None or dictionary) and plain:
        warnings.append(
            f"user/password over the plain link {plain[0]}: the user name and the handshake can be read on "
            "the radio and every message after it travels unencrypted and unauthenticated; add TLS"
        )
    return warnings


def _world_readable(path: Path) -> bool:
    try:
        return bool(path.stat().st_mode & stat.S_IROTH)
    except OSError:
        return False


def describe(security: LinkSecurity | None) -> str:
    """One line for a log: what a process proves and checks (never a password)."""
    if security is None or (security.tls is None and security.auth is None):
        return "no access control"
    parts = []
    if security.tls is not None:
        parts.append("mutual TLS" if security.tls.mutual else "TLS (server authenticated only)")
    if security.auth is not None:
        parts.append("user/password")
    return " + ".join(parts)


__all__ = [
    "LinkSecurity",
    "TlsFiles",
    "UserPassword",
    "access_control",
    "apply_security",
    "check_config",
    "check_dictionary",
    "describe",
    "endpoints",
    "identity_field",
    "protocol",
    "read_credentials",
]
