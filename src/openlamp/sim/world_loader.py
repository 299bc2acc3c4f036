"""Where a mission's world comes from: procedural tunnels, the real mine, or a user's mesh or map."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from openlamp.errors import DataError
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels

MINE_FILE = "mine_jinchuan_a.pcd"
MINE_ENV = "OPENLAMP_MINE"


def packaged_mine() -> Path | None:
    """The mine map that ships with the package (``openlamp/sim/maps``), if the install kept it."""
    path = Path(__file__).resolve().parent / "maps" / MINE_FILE
    return path if path.is_file() else None


def find_mine(start: str | Path | None = None) -> Path | None:
    """Find the real mine map: ``$OPENLAMP_MINE``, else the packaged copy, else ``shared/data/worlds/``."""
    explicit = os.environ.get(MINE_ENV)
    if explicit:
        if not Path(explicit).is_file():
            raise DataError(f"{MINE_ENV}={explicit}: no such file (point it at {MINE_FILE})")
        return Path(explicit)
    packaged = packaged_mine()
    if packaged is not None:
        return packaged
    here = Path(start or Path.cwd()).resolve()
    for folder in (here, *here.parents):
        for candidate in (folder / "shared" / "data" / "worlds" / MINE_FILE, folder / "worlds" / MINE_FILE):
            if candidate.is_file():
                return candidate
    return None


def load_world(spec: str, tunnels: TunnelConfig | None = None, seed: int = 0) -> World:
    """Return the world named by ``spec``: ``tunnels``, ``mine``, or a mesh or point-cloud file."""
    tunnels = tunnels or TunnelConfig()
    if spec == "tunnels":
        return procedural_tunnels(tunnels, seed)
    from openlamp.sim.mine import mine_world

    if spec == "mine":
        path = find_mine()
        if path is None:
            raise DataError(
                f"the real mine map ({MINE_FILE}) is missing from this install: set {MINE_ENV} to its path "
                "or pass --world PATH"
            )
        return mine_world(_points(path), tunnels, seed, join=True)
    path = Path(spec)
    if not path.is_file():
        raise DataError(f"--world {spec}: not 'tunnels', 'mine' or an existing mesh or map file")
    return mine_world(_points(path), tunnels, seed, join=False)


def _points(path: Path) -> np.ndarray:
    """Read the points of a map (PCD or PLY point cloud) or sample the surface of a mesh."""
    from openlamp.io.pointcloud import read_pcd, read_ply, xyz

    suffix = path.suffix.lower()
    if suffix == ".pcd":
        return xyz(read_pcd(path))
    if suffix == ".ply":
        try:
            return xyz(read_ply(path))
        except DataError:
            pass  # a PLY mesh rather than a point cloud: sample it below
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh")
    except (OSError, ValueError) as err:
        raise DataError(f"cannot load {path}: {err}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DataError(f"{path} holds neither a point cloud nor a triangle mesh")
    # Dense enough for the floor plan's 0.5 m cells: about 40 points per square metre.
    count = int(min(2_000_000, max(10_000, 40 * mesh.area)))
    points, _ = trimesh.sample.sample_surface_even(mesh, count, seed=0)
    return np.asarray(points, dtype=float)
