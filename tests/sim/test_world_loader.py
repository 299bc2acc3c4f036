"""Where worlds come from: the mine map ships with the package, an explicit path wins, a bad one fails."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from openlamp.errors import DataError
from openlamp.sim.world_loader import MINE_ENV, MINE_FILE, find_mine, packaged_mine


def test_the_mine_map_ships_with_the_package_beside_its_licence_and_notice() -> None:
    path = packaged_mine()
    assert path is not None and path.name == MINE_FILE
    assert path.stat().st_size > 2_000_000
    assert (path.parent / "LICENSE-mine").read_text().lstrip().startswith("Apache License")
    notice = (path.parent / "NOTICE.md").read_text()
    assert "AutomationTerry/Mine_PCR" in notice and "Apache" in notice


def test_the_packaged_mine_is_the_shared_data_file_byte_for_byte(shared_data: Path) -> None:
    path = packaged_mine()
    assert path is not None
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert digest == hashlib.sha256((shared_data / "worlds" / MINE_FILE).read_bytes()).hexdigest()


def test_find_mine_takes_the_packaged_map_without_any_shared_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(MINE_ENV, raising=False)
    assert find_mine(tmp_path) == packaged_mine()


def test_an_explicit_mine_path_wins_and_a_missing_one_is_one_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    own = tmp_path / "my_mine.pcd"
    own.write_bytes(b"not read here")
    monkeypatch.setenv(MINE_ENV, str(own))
    assert find_mine() == own
    monkeypatch.setenv(MINE_ENV, str(tmp_path / "absent.pcd"))
    with pytest.raises(DataError, match=f"{MINE_ENV}=.*absent.pcd: no such file"):
        find_mine()
