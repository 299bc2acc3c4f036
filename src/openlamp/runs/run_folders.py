"""Which files a run reads (for its record), and the folder ``lamp demo`` may write into."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from openlamp.io.folder_record import StagedFolder, read_record
from openlamp.io.output_paths import check_outputs


def run_inputs(mission: Path, profile: str | None, settings_file: Path | None) -> list[Path | None]:
    """What a run reads, for its record: the bag, the ground truth, a settings or profile file."""
    bag = mission / "bag" if (mission / "bag").is_dir() else mission
    truth = mission / "ground_truth" if (mission / "ground_truth").is_dir() else None
    profile_file = Path(profile) if profile is not None and Path(profile).is_file() else None
    return [bag, truth, settings_file, profile_file]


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
