"""The keyed-scan store: scans prepared on arrival or when first registered, the LRU cache of prepared
scans, bad scans refused, and pickling without the (unpicklable) prepared form."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import trimesh

from openlamp.errors import DataError
from openlamp.loop_closure.store import ScanStore
from openlamp.sim.lidar import LidarConfig, simulate_scan
from openlamp.sim.world import World


def room_scan(x: float) -> np.ndarray:
    """A simulated sweep inside a 20 x 12 x 4 m room with a pillar, from (x, 1, 1)."""
    room = trimesh.creation.box(extents=[20.0, 12.0, 4.0])
    room.apply_translation([0.0, 0.0, 2.0])
    room.invert()
    pillar = trimesh.creation.box(extents=[1.0, 1.0, 4.0])
    pillar.apply_translation([3.0, -2.0, 2.0])
    pose = np.eye(4)
    pose[:3, 3] = [x, 1.0, 1.0]
    config = LidarConfig(azimuth_resolution_deg=0.8, range_noise_m=0.005, dropout=0.0, max_range_m=30.0)
    world = World(trimesh.util.concatenate([room, pillar]))
    return simulate_scan(world, pose, config, np.random.default_rng(int(x * 10))).points


def test_an_unprepared_scan_is_prepared_once_when_a_registration_needs_it() -> None:
    store = ScanStore()
    store.add_unprepared(1, room_scan(0.0))
    store.add_unprepared(2, room_scan(0.5))
    assert store.preparations == 0 and len(store) == 2 and store.points(1).dtype == np.float32
    guess = np.eye(4)
    guess[0, 3] = 0.5
    first = store.verify(1, 2, guess)
    assert first.accepted, first.reason
    assert abs(first.T_target_source[0, 3] - 0.5) < 0.05
    assert store.preparations == 2
    again = store.verify(1, 2, guess)
    assert store.preparations == 2  # both stayed in the cache
    np.testing.assert_allclose(again.T_target_source, first.T_target_source)


def test_the_cache_forgets_the_least_recently_used_and_prepares_it_again() -> None:
    store = ScanStore(prepared_cache=2)
    for key, x in enumerate((0.0, 0.4, 0.8)):
        store.add(key, room_scan(x))
    assert store.preparations == 3
    store.prepared(2)
    store.prepared(1)
    assert store.preparations == 3
    store.prepared(0)  # fell out when scan 2 arrived
    assert store.preparations == 4


def test_bad_and_repeated_scans_are_refused_and_leave_the_store_as_it_was() -> None:
    store = ScanStore()
    store.add_unprepared(1, room_scan(0.0))
    with pytest.raises(DataError, match="already has a keyed scan"):
        store.add_unprepared(1, room_scan(0.2))
    with pytest.raises(DataError, match="already has a keyed scan"):
        store.add(1, room_scan(0.2))
    bad = room_scan(0.0)
    bad[5, 1] = np.nan
    with pytest.raises(DataError, match="finite"):
        store.add_unprepared(2, bad)
    with pytest.raises(DataError, match="finite"):
        store.add_unprepared(3, np.zeros((10, 2)))
    assert store.keys() == [1]
    # A scan too thin to prepare is refused when it is first registered, with a DataError.
    store.add_unprepared(4, np.random.default_rng(0).normal(size=(5, 3)))
    with pytest.raises(DataError, match="finite points"):
        store.verify(1, 4, np.eye(4))
    with pytest.raises(DataError, match="at least 2"):
        ScanStore(prepared_cache=1)


def test_a_store_pickles_with_its_scans_and_without_their_prepared_form() -> None:
    store = ScanStore()
    store.add(1, room_scan(0.0))
    store.add_unprepared(2, room_scan(0.5))
    back = pickle.loads(pickle.dumps(store))
    assert back.keys() == [1, 2]
    np.testing.assert_array_equal(back.points(2), store.points(2))
    guess = np.eye(4)
    guess[0, 3] = 0.5
    assert back.verify(1, 2, guess).accepted
    assert len(store._prepared) == 1  # pickling left the original's cache alone
