"""Keys: the one module that makes and reads pose-graph keys.

LAMP's conventions on gtsam ``Symbol``s are kept because users know them: a key is
``ord(prefix) << 56 | index``. Each robot has a lower-case prefix for its pose nodes
(``a0, a1, ...``) and an upper-case prefix for its landmarks (artifacts); ``u`` is reserved for
UWB beacons. Plain integer ids of benchmark files (prefix byte 0) are keys too and print as
plain numbers.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass

from openlamp.errors import KeyFormatError

INDEX_BITS = 56
INDEX_MASK = (1 << INDEX_BITS) - 1
UWB_PREFIX = "u"
RESERVED_PREFIXES = frozenset({UWB_PREFIX})

_KEY_TEXT = re.compile(r"^([A-Za-z]?)(\d+)$")


def make_key(prefix: str, index: int) -> int:
    """Return the integer key of ``prefix`` and ``index`` (gtsam ``Symbol(prefix, index).key()``)."""
    if len(prefix) != 1 or not prefix.isascii() or not prefix.isalpha():
        raise KeyFormatError(f"key prefix must be one ASCII letter, got {prefix!r}")
    if not 0 <= index <= INDEX_MASK:
        raise KeyFormatError(f"key index must be in [0, 2^56), got {index}")
    return (ord(prefix) << INDEX_BITS) | index


def key_prefix(key: int) -> str:
    """Return the prefix letter of ``key``, or ``""`` for a plain integer id."""
    _check_key(key)
    code = key >> INDEX_BITS
    return chr(code) if code else ""


def key_index(key: int) -> int:
    """Return the index part of ``key`` (the whole key for a plain integer id)."""
    _check_key(key)
    return key & INDEX_MASK


def format_key(key: int) -> str:
    """Print ``key`` as ``"a12"`` (or ``"17"`` for a plain integer id)."""
    return f"{key_prefix(key)}{key_index(key)}"


def parse_key(text: str) -> int:
    """Read ``"a12"`` (a Symbol) or ``"17"`` (a plain id) into an integer key."""
    match = _KEY_TEXT.match(text.strip())
    if match is None:
        raise KeyFormatError(
            f"cannot read key {text!r}: expected a letter and a number such as 'a12', or a number"
        )
    prefix, digits = match.groups()
    index = int(digits)
    return make_key(prefix, index) if prefix else _plain(index)


def _plain(index: int) -> int:
    if not 0 <= index <= INDEX_MASK:
        raise KeyFormatError(f"plain integer id must be in [0, 2^56), got {index}")
    return index


def _check_key(key: int) -> None:
    if key < 0 or key >> 64:
        raise KeyFormatError(f"key {key} is not a 64-bit unsigned integer")
    code = key >> INDEX_BITS
    if code and not (chr(code).isascii() and chr(code).isalpha()):
        raise KeyFormatError(f"key {key} has prefix byte {code}, which is not an ASCII letter")


def is_symbol(key: int) -> bool:
    """Return True when ``key`` carries a letter prefix (a gtsam Symbol), False for a plain id."""
    return key_prefix(key) != ""


@dataclass(frozen=True)
class Robot:
    """A robot's name and its two key prefixes (pose nodes lower case, landmarks upper case)."""

    name: str
    pose_prefix: str
    landmark_prefix: str

    def pose_key(self, index: int) -> int:
        """Return the key of this robot's ``index``-th pose node."""
        return make_key(self.pose_prefix, index)

    def landmark_key(self, index: int) -> int:
        """Return the key of this robot's ``index``-th landmark."""
        return make_key(self.landmark_prefix, index)


class RobotRegistry(Mapping[str, Robot]):
    """The robots of a mission by name, with prefixes checked for clashes and conventions."""

    def __init__(self, robots: Iterable[Robot] = ()) -> None:
        self._by_name: dict[str, Robot] = {}
        self._by_prefix: dict[str, Robot] = {}
        for robot in robots:
            self.add(robot)

    def add(self, robot: Robot) -> Robot:
        """Register ``robot``; raise KeyFormatError on a bad or clashing prefix or a repeated name."""
        if not robot.name or not robot.name.isidentifier():
            raise KeyFormatError(f"robot name must be a non-empty identifier, got {robot.name!r}")
        if robot.name in self._by_name:
            raise KeyFormatError(f"robot {robot.name!r} is already registered")
        pose, land = robot.pose_prefix, robot.landmark_prefix
        make_key(pose, 0)
        make_key(land, 0)
        if not pose.islower():
            raise KeyFormatError(f"robot {robot.name!r}: pose prefix must be lower case, got {pose!r}")
        if not land.isupper():
            raise KeyFormatError(f"robot {robot.name!r}: landmark prefix must be upper case, got {land!r}")
        for prefix in (pose, land):
            if prefix in RESERVED_PREFIXES:
                raise KeyFormatError(f"robot {robot.name!r}: prefix {prefix!r} is reserved for UWB beacons")
            owner = self._by_prefix.get(prefix)
            if owner is not None:
                raise KeyFormatError(
                    f"robot {robot.name!r}: prefix {prefix!r} is already used by robot {owner.name!r}"
                )
        self._by_name[robot.name] = robot
        self._by_prefix[pose] = robot
        self._by_prefix[land] = robot
        return robot

    def add_default(self, name: str) -> Robot:
        """Register ``name`` with the first free lower-case letter and its upper case (LAMP's habit)."""
        for code in range(ord("a"), ord("z") + 1):
            letter = chr(code)
            if letter in RESERVED_PREFIXES or letter in self._by_prefix or letter.upper() in self._by_prefix:
                continue
            return self.add(Robot(name, letter, letter.upper()))
        raise KeyFormatError("no free key prefix left for another robot")

    @classmethod
    def from_entries(cls, entries: Iterable[str]) -> RobotRegistry:
        """Robots named ``NAME`` (the next free prefix, in order, as ``lamp run`` gives a bag's robots in
        name order) or ``NAME=PREFIX``; raise KeyFormatError naming a bad entry."""
        registry = cls()
        for entry in entries:
            name, _, prefix = (word.strip() for word in str(entry).partition("="))
            if not name:
                raise KeyFormatError(f"robot {entry!r}: a robot without a name")
            if prefix:
                registry.add(Robot(name, prefix.lower(), prefix.upper()))
            else:
                registry.add_default(name)
        return registry

    def robot_of(self, key: int) -> Robot:
        """Return the robot that owns ``key``; raise KeyFormatError for an unknown prefix."""
        prefix = key_prefix(key)
        robot = self._by_prefix.get(prefix)
        if robot is None:
            known = ", ".join(sorted(self._by_prefix)) or "none"
            raise KeyFormatError(
                f"key {format_key(key)} has prefix {prefix!r} of no known robot (known: {known})"
            )
        return robot

    def __getitem__(self, name: str) -> Robot:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyFormatError(f"unknown robot {name!r}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._by_name)

    def __len__(self) -> int:
        return len(self._by_name)


def key_group(key: int) -> str:
    """Return the trajectory a key belongs to, for grouping: its prefix, or ``""`` for plain ids."""
    return key_prefix(key)


def is_landmark(key: int) -> bool:
    """Return True for a landmark key: an upper-case robot prefix or the UWB prefix ``u``."""
    prefix = key_prefix(key)
    return prefix.isupper() or prefix == UWB_PREFIX
