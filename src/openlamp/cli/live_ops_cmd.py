"""``lamp status`` and ``lamp operator``: watch a live base station and give it an operator's commands.

Both connect to the base (or to the Zenoh router between them). The base publishes its status every
second on ``openlamp/status``; an operator command goes out on ``openlamp/operator`` again every
half second until the base's status lists its stamp (then it was logged and applied) or the time
runs out. ``snapshot DIR`` goes out the same way on ``openlamp/snapshot``; the status then says
whether the base wrote ``lamp run``'s outputs of now into DIR, or why not.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer

from openlamp.cli.app import QuietOpt, console, fail
from openlamp.cli.live_cmd import ConnectOpt, SecurityOpt, ZenohConfigOpt
from openlamp.errors import ConfigError, OpenLampError

TimeoutOpt = Annotated[
    float, typer.Option("--timeout", min=0.1, help="Seconds to wait for the base's status.")
]
ACTIONS = ("close", "reject", "restore", "ignore", "restore-robot")
"""The actions that are messages to the base station (``snapshot`` is one to the live base)."""


def _link(connect: list[str] | None, zenoh_config: Path | None, security: Path | None, role: str) -> Any:
    import os

    from openlamp.runtime.zenoh_link import STATUS_KEY, ZenohLink

    config = None if zenoh_config is None else str(zenoh_config)
    link = ZenohLink(f"{role}-{os.getpid()}", [], connect or [], config_file=config, security=security)
    link.subscribe(STATUS_KEY)
    return link


def next_status(link: Any, timeout_s: float) -> dict[str, Any]:
    """The next status the base publishes (ConfigError when none comes within ``timeout_s``)."""
    from openlamp.errors import WireError
    from openlamp.io import wire

    until = time.monotonic() + timeout_s
    while (left := until - time.monotonic()) > 0:
        item = link.receive(min(left, 0.2))
        if item is None:
            continue
        try:
            body = wire.decode(item[1]).body
        except WireError:
            continue
        if isinstance(body, dict):
            return body
    raise ConfigError(f"no status from the base within {timeout_s:g} s: is lamp base running and linked?")


def _position(position: list[float] | None, frame: str | None) -> str:
    """A robot's position for the table, marked (own) while it is in the robot's own map frame."""
    if position is None:
        return "-"
    text = " ".join(f"{v:.1f}" for v in position)
    return text if frame == "base" else f"{text} (own)"


def status_table(status: dict[str, Any]) -> Any:
    """The robots of a base's status as a table: last node, backlog, link, pose."""
    from rich.table import Table

    table = Table(title=f"lamp base: {status.get('nodes', 0)} nodes, {status.get('solves', 0)} solves")
    for column in (
        "robot",
        "last node",
        "acked",
        "backlog",
        "taken refused",
        "link",
        "heard",
        "position (m)",
    ):
        table.add_column(column, justify="left" if column in ("robot", "link") else "right")
    for name, robot in status.get("robots", {}).items():
        heard = robot.get("heard_s_ago")
        position = robot.get("position")
        table.add_row(
            name,
            robot.get("last_node") or "-",
            str(robot.get("acked", 0)),
            str(robot.get("backlog", 0)),
            str(robot.get("refused_items", 0)),
            "up" if robot.get("linked") else "down",
            "-" if heard is None else f"{heard:.1f} s ago",
            _position(position, robot.get("position_frame")),
        )
    refused = status.get("refused", {})
    table.caption = "positions in the base's frame; (own): the robot's own, before its first node is merged\n"
    table.caption += "refused: " + (", ".join(f"{k} {v}" for k, v in sorted(refused.items())) or "none")
    return table


def status(
    connect: ConnectOpt = None,
    once: Annotated[bool, typer.Option("--once", help="Print one table and exit.")] = False,
    timeout: TimeoutOpt = 10.0,
    zenoh_config: ZenohConfigOpt = None,
    security: SecurityOpt = None,
) -> None:
    """Show a live base station: each robot's last node, backlog and link, and the refused messages."""
    try:
        with _link(connect, zenoh_config, security, "status") as link:
            current = next_status(link, timeout)
            if once:
                console.print(status_table(current))
                return
            from rich.live import Live

            with Live(status_table(current), console=console, auto_refresh=False) as shown:
                while True:
                    current = next_status(link, timeout)
                    shown.update(status_table(current), refresh=True)
    except KeyboardInterrupt:
        return
    except OpenLampError as err:
        raise fail(err) from None


def operator_message(action: str, args: list[str], stamp: float) -> Any:
    """The ManualLoopClosure or OperatorCommand an operator's words mean (ConfigError when they do not)."""
    from openlamp.core.keys import parse_key
    from openlamp.core.messages import ManualLoopClosure, OperatorAction, OperatorCommand

    if action not in ACTIONS:
        raise ConfigError(f"unknown operator action {action!r}: one of {', '.join(ACTIONS)}")
    if action in ("ignore", "restore-robot"):
        if len(args) != 1:
            raise ConfigError(f"{action} takes one robot name")
        kind: OperatorAction = "ignore_robot" if action == "ignore" else "restore_robot"
        return OperatorCommand(stamp, kind, robot=args[0])
    words = args[0].replace(",", " ").replace("-", " ").split() if len(args) == 1 else args
    if len(words) != 2:
        raise ConfigError(f"{action} takes two pose keys (a12 b7) or an edge a12-b7")
    key, other = (parse_key(word) for word in words)
    if action == "close":
        return ManualLoopClosure(stamp, key, other)
    return OperatorCommand(stamp, "reject" if action == "reject" else "restore", key, other)


def send_until_answered(
    link: Any, key: str, payload: bytes, answered: Any, timeout_s: float, what: str
) -> dict[str, Any]:
    """Publish ``payload`` on ``key`` every half second or so until a status makes ``answered`` true;
    that status (ConfigError after ``timeout_s``)."""
    until = time.monotonic() + timeout_s
    while time.monotonic() < until:
        link.publish(key, payload)
        try:
            current = next_status(link, min(1.5, max(until - time.monotonic(), 0.1)))
        except ConfigError:
            continue
        if answered(current):
            return current
    raise ConfigError(f"the base did not confirm the {what} within {timeout_s:g} s")


def snapshot(link: Any, folder: Path, timeout_s: float) -> str:
    """Ask the base to write its outputs of now into ``folder`` (on its computer); where it wrote them
    (ConfigError with the base's reason when it would not, or after ``timeout_s``)."""
    from openlamp.io import wire
    from openlamp.runtime.zenoh_link import SNAPSHOT_KEY

    if not folder.is_absolute():
        raise ConfigError(f"snapshot takes an absolute path on the base's computer, not {folder}")
    stamp = time.time()  # the request's name: the base lists the answers by stamp
    payload = wire.encode({"snapshot": str(folder), "stamp": stamp}, "")

    def answer(current: dict[str, Any]) -> list[Any] | None:
        return next((item for item in current.get("snapshots", []) if item[0] == stamp), None)

    current = send_until_answered(link, SNAPSHOT_KEY, payload, answer, timeout_s, "snapshot")
    _, done, what = answer(current) or (stamp, False, "no answer")
    if not done:
        raise ConfigError(f"the base wrote no snapshot: {what}")
    return str(what)


def operator(
    action: Annotated[
        str, typer.Argument(help=f"One of {', '.join(ACTIONS)}, snapshot.", show_default=False)
    ],
    args: Annotated[
        list[str],
        typer.Argument(
            help="close KEY_A KEY_B | reject EDGE | restore EDGE (EDGE: KEY_A-KEY_B) | ignore ROBOT | "
            "restore-robot ROBOT | snapshot DIR (an absolute path on the base's computer, new or empty)",
            show_default=False,
        ),
    ],
    connect: ConnectOpt = None,
    timeout: TimeoutOpt = 10.0,
    zenoh_config: ZenohConfigOpt = None,
    security: SecurityOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Give a live base station an operator's command; exit 0 once its status shows it was taken."""
    from openlamp.io import wire
    from openlamp.runtime.zenoh_link import OPERATOR_KEY

    try:
        if action == "snapshot":
            if len(args) != 1:
                raise ConfigError("snapshot takes one folder")
            with _link(connect, zenoh_config, security, "operator") as link:
                where = snapshot(link, Path(args[0]), timeout)
            if not quiet:
                console.print(f"lamp operator: the base wrote its outputs of now into {where}")
            return
        stamp = time.time()  # also the command's name: the base lists the stamps it took
        payload = wire.encode(operator_message(action, args, stamp), "")
        with _link(connect, zenoh_config, security, "operator") as link:
            send_until_answered(
                link,
                OPERATOR_KEY,
                payload,
                lambda s: stamp in s.get("operator_stamps", []),
                timeout,
                "command",
            )
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        console.print(f"lamp operator: {action} {' '.join(args)} taken by the base")
