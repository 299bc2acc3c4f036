"""Which files a run reads (for its record), and the folder ``lamp demo`` may write into."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from openlamp.io.bag_open import as_paths
from openlamp.io.folder_record import StagedFolder, read_record
from openlamp.io.output_paths import check_outputs


def mission_bags(missions: Path | Sequence[Path]) -> Path | tuple[Path, ...]:
    """The bag of each mission folder (its ``bag/``) or bag given: one path, or a tuple of several."""
    bags = tuple(m / "bag" if (m / "bag").is_dir() else m for m in as_paths(missions))
    return bags[0] if len(bags) == 1 else bags


def run_inputs(
    mission: Path | Sequence[Path], profile: str | None, settings_file: Path | None, truth: Path | None = None
) -> list[Path | None]:
    """What a run reads, for its record: the bags, the ground truth, a settings or profile file.

    The ground truth is ``truth`` when given, else the one beside a single mission folder.
    """
    missions = as_paths(mission)
    bag = mission_bags(mission)
    bags = [bag] if isinstance(bag, Path) else list(bag)
    if truth is None and len(missions) == 1 and (missions[0] / "ground_truth").is_dir():
        truth = missions[0] / "ground_truth"
    profile_file = Path(profile) if profile is not None and Path(profile).is_file() else None
    return [*bags, truth, settings_file, profile_file]


def demo_folder(output: Path, inputs: Sequence[Path | None]) -> StagedFolder:
    """The demo's folder: new, empty, or a finished demo, which a new demo replaces whole.

    ``make demo`` runs again on the same folder, so a demo needs no --overwrite to replace its own
    finished one; a folder of an older openlamp's demo (``mission/`` and ``run/`` alone, no
    record) is replaced too. Any other folder is refused (ConfigError).
    """
    check_outputs(inputs, folders={"-o": output})
    record = read_record(output) if output.is_dir() else None
    old_layout = (
        record is None
        and output.is_dir()
        and {p.name for p in output.iterdir()} == {"mission", "run"}
        and (output / "mission" / "mission.yaml").is_file()
        and (output / "run" / "summary.json").is_file()
    )
    own = (record is not None and record.get("kind") == "demo") or old_layout
    return StagedFolder(output, "demo", inputs, own, replace_unrecorded=old_layout)
