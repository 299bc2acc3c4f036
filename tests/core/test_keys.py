"""Tests of openlamp.core.keys: making, reading and printing keys, and the robot registry."""

from __future__ import annotations

import gtsam
import pytest

from openlamp.core.keys import (
    INDEX_BITS,
    INDEX_MASK,
    UWB_PREFIX,
    Robot,
    RobotRegistry,
    format_key,
    is_landmark,
    is_symbol,
    key_group,
    key_index,
    key_prefix,
    make_key,
    parse_key,
)
from openlamp.errors import KeyFormatError, OpenLampError

LARGE_INDICES = [0, 1, 12, 2**31, 2**32 + 7, 2**53 + 1, INDEX_MASK - 1, INDEX_MASK]


# ---- make_key / parse_key / format_key ------------------------------------------------------------


def test_parse_key_reads_symbol_and_plain_ids() -> None:
    assert parse_key("a12") == make_key("a", 12)
    assert parse_key("17") == 17
    assert parse_key("Z0") == ord("Z") << INDEX_BITS


def test_parse_key_ignores_surrounding_whitespace() -> None:
    assert parse_key("  b3\n") == make_key("b", 3)


def test_format_key_prints_symbols_and_plain_ids() -> None:
    assert format_key(make_key("a", 12)) == "a12"
    assert format_key(17) == "17"
    assert format_key(0) == "0"


@pytest.mark.parametrize("text", ["a12", "17", "a0", "0", "Z99", "u3"])
def test_format_key_inverts_parse_key(text: str) -> None:
    assert format_key(parse_key(text)) == text


@pytest.mark.parametrize("prefix", ["a", "b", "z", "A", "Z", "u"])
@pytest.mark.parametrize("index", LARGE_INDICES)
def test_make_key_round_trips_through_text_for_large_indices(prefix: str, index: int) -> None:
    key = make_key(prefix, index)
    assert key_prefix(key) == prefix
    assert key_index(key) == index
    assert parse_key(format_key(key)) == key
    assert format_key(key) == f"{prefix}{index}"


@pytest.mark.parametrize("index", LARGE_INDICES)
def test_plain_ids_round_trip_through_text_for_large_indices(index: int) -> None:
    assert parse_key(str(index)) == index
    assert format_key(index) == str(index)
    assert key_prefix(index) == ""
    assert key_index(index) == index
    assert not is_symbol(index)


@pytest.mark.parametrize(
    ("prefix", "index"), [("a", 12), ("b", 0), ("x", 123456789), ("L", 7), ("a", INDEX_MASK)]
)
def test_make_key_equals_the_gtsam_symbol_key(prefix: str, index: int) -> None:
    symbol = gtsam.Symbol(prefix, index)
    key = make_key(prefix, index)
    assert key == symbol.key()
    # Symbol.string() truncates long indices (a gtsam buffer limit), so compare the parts.
    assert key_index(key) == symbol.index()
    assert key_prefix(key) == chr(symbol.chr())
    assert format_key(key) == f"{chr(symbol.chr())}{symbol.index()}"
    assert gtsam.Symbol(key).key() == key


def test_key_is_prefix_byte_shifted_by_56_or_index() -> None:
    assert make_key("a", 12) == (ord("a") << 56) | 12 == gtsam.Symbol("a", 12).key()


def test_is_symbol_and_key_group_tell_symbols_from_plain_ids() -> None:
    assert is_symbol(make_key("c", 5))
    assert not is_symbol(5)
    assert key_group(make_key("c", 5)) == "c"
    assert key_group(5) == ""


# ---- rejection of bad input -----------------------------------------------------------------------


@pytest.mark.parametrize("prefix", ["", "ab", "1", "_", "-", " ", "é", "Ω"])
def test_make_key_rejects_a_prefix_that_is_not_one_ascii_letter(prefix: str) -> None:
    with pytest.raises(KeyFormatError, match="key prefix must be one ASCII letter"):
        make_key(prefix, 0)


@pytest.mark.parametrize("index", [-1, -(2**60), INDEX_MASK + 1, 2**64])
def test_make_key_rejects_a_negative_or_too_large_index(index: int) -> None:
    with pytest.raises(KeyFormatError, match=r"key index must be in \[0, 2\^56\)"):
        make_key("a", index)


@pytest.mark.parametrize(
    "text", ["a-1", "12a", "", "   ", "ab12", "a", "a1.5", "a 1", "-3", "a+1", "0x10", "aa"]
)
def test_parse_key_rejects_garbage_strings(text: str) -> None:
    with pytest.raises(KeyFormatError, match="cannot read key"):
        parse_key(text)


def test_parse_key_rejects_a_symbol_index_out_of_range() -> None:
    with pytest.raises(KeyFormatError, match=r"key index must be in \[0, 2\^56\)"):
        parse_key(f"a{INDEX_MASK + 1}")


def test_parse_key_rejects_a_plain_id_out_of_range() -> None:
    with pytest.raises(KeyFormatError, match=r"plain integer id must be in \[0, 2\^56\)"):
        parse_key(str(INDEX_MASK + 1))


@pytest.mark.parametrize("key", [-1, 2**64, 2**70])
def test_key_prefix_rejects_a_key_that_is_not_64_bit_unsigned(key: int) -> None:
    with pytest.raises(KeyFormatError, match="is not a 64-bit unsigned integer"):
        key_prefix(key)
    with pytest.raises(KeyFormatError, match="is not a 64-bit unsigned integer"):
        key_index(key)


@pytest.mark.parametrize("code", [1, ord("0"), ord("@"), ord("["), 127, 255])
def test_key_prefix_rejects_a_prefix_byte_that_is_not_a_letter(code: int) -> None:
    with pytest.raises(KeyFormatError, match=f"prefix byte {code}, which is not an ASCII letter"):
        format_key((code << INDEX_BITS) | 4)


def test_key_format_error_is_an_openlamp_error() -> None:
    with pytest.raises(OpenLampError):
        parse_key("a-1")


# ---- Robot and RobotRegistry ----------------------------------------------------------------------


def test_robot_makes_pose_and_landmark_keys_with_its_prefixes() -> None:
    robot = Robot("husky1", "a", "A")
    assert robot.pose_key(3) == make_key("a", 3)
    assert robot.landmark_key(4) == make_key("A", 4)


def test_registry_add_registers_a_robot_by_name_and_prefix() -> None:
    registry = RobotRegistry()
    robot = registry.add(Robot("husky1", "a", "A"))
    assert registry["husky1"] is robot
    assert len(registry) == 1
    assert list(registry) == ["husky1"]
    assert "husky1" in registry
    assert registry.robot_of(make_key("a", 7)) is robot
    assert registry.robot_of(make_key("A", 2)) is robot


def test_registry_takes_robots_in_its_constructor() -> None:
    registry = RobotRegistry([Robot("r1", "a", "A"), Robot("r2", "b", "B")])
    assert list(registry) == ["r1", "r2"]
    assert registry.robot_of(make_key("b", 0)).name == "r2"


def test_registry_add_default_takes_the_first_free_letter_and_skips_u() -> None:
    registry = RobotRegistry()
    names = [f"r{i}" for i in range(25)]
    robots = [registry.add_default(name) for name in names]
    letters = [r.pose_prefix for r in robots]
    assert letters == [chr(c) for c in range(ord("a"), ord("z") + 1) if chr(c) != UWB_PREFIX]
    assert "u" not in letters
    assert all(r.landmark_prefix == r.pose_prefix.upper() for r in robots)
    assert robots[0] == Robot("r0", "a", "A")
    assert robots[20] == Robot("r20", "v", "V")


def test_registry_add_default_skips_a_letter_whose_upper_case_is_taken() -> None:
    registry = RobotRegistry([Robot("r1", "a", "C")])
    assert registry.add_default("r2") == Robot("r2", "b", "B")
    assert registry.add_default("r3") == Robot("r3", "d", "D")


def test_registry_add_default_fails_when_no_letter_is_left() -> None:
    registry = RobotRegistry()
    for i in range(25):
        registry.add_default(f"r{i}")
    with pytest.raises(KeyFormatError, match="no free key prefix left"):
        registry.add_default("one_too_many")


def test_registry_rejects_a_pose_prefix_used_by_another_robot() -> None:
    registry = RobotRegistry([Robot("r1", "a", "A")])
    with pytest.raises(KeyFormatError, match="prefix 'a' is already used by robot 'r1'"):
        registry.add(Robot("r2", "a", "B"))


def test_registry_rejects_a_landmark_prefix_used_by_another_robot() -> None:
    registry = RobotRegistry([Robot("r1", "a", "A")])
    with pytest.raises(KeyFormatError, match="prefix 'A' is already used by robot 'r1'"):
        registry.add(Robot("r2", "b", "A"))


def test_registry_is_unchanged_after_a_rejected_robot() -> None:
    registry = RobotRegistry([Robot("r1", "a", "A")])
    with pytest.raises(KeyFormatError):
        registry.add(Robot("r2", "b", "A"))
    assert list(registry) == ["r1"]
    with pytest.raises(KeyFormatError, match="no known robot"):
        registry.robot_of(make_key("b", 0))
    assert registry.add(Robot("r2", "b", "B")).name == "r2"


def test_registry_rejects_the_reserved_uwb_prefix() -> None:
    registry = RobotRegistry()
    with pytest.raises(KeyFormatError, match="prefix 'u' is reserved for UWB beacons"):
        registry.add(Robot("r1", "u", "U"))


def test_registry_rejects_an_upper_case_pose_prefix() -> None:
    with pytest.raises(KeyFormatError, match="pose prefix must be lower case, got 'A'"):
        RobotRegistry().add(Robot("r1", "A", "B"))


def test_registry_rejects_a_lower_case_landmark_prefix() -> None:
    with pytest.raises(KeyFormatError, match="landmark prefix must be upper case, got 'b'"):
        RobotRegistry().add(Robot("r1", "a", "b"))


@pytest.mark.parametrize(("pose", "landmark"), [("", "A"), ("ab", "A"), ("a", "1"), ("é", "A")])
def test_registry_rejects_a_prefix_that_is_not_one_ascii_letter(pose: str, landmark: str) -> None:
    with pytest.raises(KeyFormatError, match="key prefix must be one ASCII letter"):
        RobotRegistry().add(Robot("r1", pose, landmark))


def test_registry_rejects_a_repeated_name() -> None:
    registry = RobotRegistry([Robot("r1", "a", "A")])
    with pytest.raises(KeyFormatError, match="robot 'r1' is already registered"):
        registry.add(Robot("r1", "b", "B"))
    with pytest.raises(KeyFormatError, match="robot 'r1' is already registered"):
        registry.add_default("r1")


@pytest.mark.parametrize("name", ["", "two words", "1robot", "a-b"])
def test_registry_rejects_a_name_that_is_not_an_identifier(name: str) -> None:
    with pytest.raises(KeyFormatError, match="robot name must be a non-empty identifier"):
        RobotRegistry().add(Robot(name, "a", "A"))


def test_registry_robot_of_rejects_an_unknown_prefix() -> None:
    registry = RobotRegistry([Robot("r1", "a", "A"), Robot("r2", "b", "B")])
    with pytest.raises(
        KeyFormatError, match=r"key c4 has prefix 'c' of no known robot \(known: A, B, a, b\)"
    ):
        registry.robot_of(make_key("c", 4))


def test_registry_robot_of_rejects_a_plain_id() -> None:
    with pytest.raises(KeyFormatError, match=r"key 4 has prefix '' of no known robot \(known: none\)"):
        RobotRegistry().robot_of(4)


def test_registry_lookup_of_an_unknown_name_raises_key_format_error() -> None:
    with pytest.raises(KeyFormatError, match="unknown robot 'nobody'"):
        RobotRegistry()["nobody"]


def test_is_landmark_is_true_for_upper_case_and_uwb_prefixes_only() -> None:
    assert is_landmark(make_key("A", 0))
    assert is_landmark(make_key("Z", 99))
    assert is_landmark(make_key(UWB_PREFIX, 1))
    assert not is_landmark(make_key("a", 0))
    assert not is_landmark(make_key("b", 3))
    assert not is_landmark(12)
