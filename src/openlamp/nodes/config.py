"""The settings of the two nodes: ``RobotConfig`` (each robot's LAMP) and ``BaseConfig`` (the base station).

Each section is a frozen pydantic model of the room it configures; a settings file (``lamp run --settings``)
holds only what it changes. Every field's docstring begins with one sentence that ``lamp settings`` writes
beside it; what follows that sentence (the measurements behind a default) stays here.

A renamed setting is read under its old name for one release (``RENAMED``, with a DeprecationWarning).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from openlamp.backend.robust import RobustConfig
from openlamp.backend.solvers import SolverConfig
from openlamp.core.geometry import FloatArray
from openlamp.core.keys import RobotRegistry
from openlamp.core.ranges import AngleDeg, OffsetM
from openlamp.errors import KeyFormatError
from openlamp.frontend.fusion import FusionConfig
from openlamp.frontend.scan_filter import ScanFilterConfig
from openlamp.loop_closure.descriptors import DescriptorConfig
from openlamp.loop_closure.frame_ties import FrameTieConfig
from openlamp.loop_closure.search import SearchConfig
from openlamp.loop_closure.seeds import SeedWaitConfig
from openlamp.loop_closure.verify import GicpConfig
from openlamp.mapping.artifact_table import AssociationConfig
from openlamp.mapping.voxel_map import VoxelMapConfig

SECOND_OPINION_SHIFT_M = 2.0
"""How far (m) the base station shifts a closure to register it again."""


def move_renamed(
    data: Mapping[str, Any], renamed: Mapping[str, str]
) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """``data`` with each old key of ``renamed`` (a dotted path) moved to its new path; and the moves made.

    A key given under both its old and its new name is a ValueError (which of the two is meant?).
    """
    out: dict[str, Any] = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    moves = []
    for old, new in renamed.items():
        *old_parents, old_key = old.split(".")
        holder: Any = out
        for part in old_parents:
            holder = holder.get(part) if isinstance(holder, dict) else None
        if not isinstance(holder, dict) or old_key not in holder:
            continue
        value = holder.pop(old_key)
        *new_parents, new_key = new.split(".")
        target = out
        for part in new_parents:
            inner = target.get(part)
            inner = dict(inner) if isinstance(inner, dict) else {}
            target[part] = inner
            target = inner
        if new_key in target:
            raise ValueError(f"{old} and {new} are one setting (the old name and the new): give {new} only")
        target[new_key] = value
        moves.append((old, new))
    return out, moves


class _RenamedSettings(BaseModel):
    """A settings section that reads the old names of its ``RENAMED`` settings, each with a warning."""

    RENAMED: ClassVar[dict[str, str]] = {}

    @model_validator(mode="before")
    @classmethod
    def _old_names(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        data, moves = move_renamed(data, cls.RENAMED)
        for old, new in moves:
            warnings.warn(
                f"{cls.__name__}: {old} is now {new} (the old name is read until the next release)",
                DeprecationWarning,
                stacklevel=3,
            )
        return data


def _check_local_map(gicp: GicpConfig, search: SearchConfig) -> None:
    """Refuse a closure's local map that would reach as far as its source's odometry neighbours."""
    span, skip = gicp.local_map_m, search.skip_recent_m
    if span is not None and 2.0 * span > skip:
        # A closure's map must stay as far from its source, in travel, as it reaches: a map
        # reaching the source's odometry neighbours would turn an odometry step into a closure.
        raise ValueError(
            f"gicp.local_map_m ({span:g}) must be at most half of search.skip_recent_m ({skip:g})"
        )


class BaseExperiments(BaseModel):
    """For comparisons in the benchmarks, not for tuning: switches that turn off a saving of the base."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    incremental_pcm: bool = True
    """Keep one PCM between solves and give it only the new edges (False: PCM afresh in every solve).

    A full solve, and any change of the artifact association of landmarks it has seen, start it afresh."""
    warm_solves: bool = True
    """Solve warm between full solves (False: GTSAM's GNC from the estimates in every solve, as LAMP did).

    ``robust_optimize(warm=True)``; GNC every time is many times slower."""
    cold_final_solve: bool = False
    """Make the last solve of a mission GTSAM's GNC over every PCM survivor instead of a warm one.

    On a 180 s 3-robot mission: the same closures and ATE to 1 mm, and 4.5 s more."""


class RobotExperiments(BaseModel):
    """For comparisons in the benchmarks, not for tuning: each switch turns off a saving of the robots."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    incremental_pcm: bool = True
    """Keep one PCM between solves (``backend.pcm.KeptPcm``; False: PCM afresh in every solve)."""
    revise_artifacts: bool = True
    """After every solve, decide again which landmarks are one artifact (``mapping.artifact_table``)."""


class BaseConfig(_RenamedSettings):
    """Settings of the base station (metres of travel, seconds of mission time)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    RENAMED: ClassVar[dict[str, str]] = {
        "max_translation_sigma_m": "max_closure_sigma_m",
        "gicp.degeneracy": "gicp.closure_degeneracy_share",
        "gicp.ambiguity_shift_m": "gicp.second_opinion_shift_m",
        "incremental_pcm": "experiments.incremental_pcm",
        "warm_solves": "experiments.warm_solves",
        "cold_final_solve": "experiments.cold_final_solve",
    }
    """Old names (dotted paths) of settings that were renamed or moved, and their new ones."""

    search: SearchConfig = SearchConfig(max_candidates=3, reclose_distance_m=7.5)
    """The base station's search for loop-closure candidates between and within the robots."""
    intra_robot: bool = True
    """Also search closures within each robot (the base has every robot's scans)."""
    shared_start_frame: bool = False
    """Take every robot to start in one frame, gate or none: the radius search then pairs any robots.

    Without it, robots that no gate put in the world frame are paired by place recognition only,
    until a closure ties their frames (``loop_closure.frames``). Set it when robots without a gate
    all started from one spot, facing one way."""
    frame_ties: FrameTieConfig = FrameTieConfig()
    """When closures between robots in unrelated frames (no gate, no tie yet) tie the two frames.

    Such closures are held, not solved: measured against estimates tens of metres apart, the
    first one's residual was so large that the back-end refused every true one on a split KITTI
    sequence, and moving a robot on one closure let a false descriptor match (34 m off) carry a
    robot and draw four false radius closures after it (``loop_closure.frame_ties``)."""
    gicp: GicpConfig = GicpConfig(second_opinion_shift_m=SECOND_OPINION_SHIFT_M)
    """The base station's loop-closure verifier, with a second opinion on every closure it would accept.

    On the seed-7 mine mission, with the robots settling on degenerate refusals, a mutually
    consistent group of six inter-robot closures 2.6-3.1 m off, each claiming 8 cm, got through
    PCM. Registered again from 2 m either way along x and y, each found a second passing fit about
    3 m away, and none of 283 true closures did (the farthest came back 3 cm away); with this
    second opinion the same replay refuses eight as ambiguous and accepts no false closure."""
    prepared_cache: int = Field(400, ge=2, le=1_000_000)
    """Keyed scans kept ready for GICP (the rest are prepared again when a candidate needs them)."""
    budget_per_step: int = Field(4, ge=1, le=100_000)
    """Candidates registered per step (inline verification)."""
    inline_verification: bool = True
    """Register candidates inside ``step`` (replay); False leaves them to ``verification_jobs``."""
    queue_limit: int = Field(200, ge=1, le=10_000_000)
    """Candidates waiting beyond this are dropped, the lowest priority first."""
    solve_period_s: float = Field(30.0, gt=0.0, le=86_400.0)
    """New data without a closure is folded in at least this often."""
    min_solve_gap_s: float = Field(10.0, ge=0.0, le=86_400.0)
    """Closures found within this much mission time of a solve wait for the next one."""
    descriptors: DescriptorConfig | None = DescriptorConfig()
    """Place recognition between robots on keyed-scan descriptors (None: radius search only)."""
    descriptor_candidates: int = Field(2, ge=1, le=10_000)
    """Best descriptor matches per new node that are queued for registration."""
    seeds: SeedWaitConfig = SeedWaitConfig()
    """How long the loop seeds naming another robot's place wait for their places (``loop_closure.seeds``)."""
    max_closure_sigma_m: float = Field(0.5, gt=0.0, le=10_000.0)
    """A registration leaving a translation direction more uncertain than this (m) is refused as a closure.

    A featureless corridor leaves one so: a closure whose true error was 1.3 m along a corridor passed
    every other check. The robots refuse at the same value (``RobotConfig.max_closure_sigma_m``)."""
    robust: RobustConfig = RobustConfig(solver=SolverConfig(init="given"))
    """The robust back-end of every solve (``robust_optimize``, warm)."""
    # At most 1e9 s, not a day: a period longer than any mission is how a benchmark turns the GNC off.
    gnc_period_s: float = Field(60.0, ge=0.0, le=1e9)
    """Every this often a solve judges again the closures earlier solves rejected by their residual."""
    doubt_gate_priors: bool = True
    """Let the robust back-end reject a robot's gate prior that its closures with the others contradict.

    A calibration far off is rejected as a false closure is. With two robots the first
    robot's (the smallest key prefix) is kept: one prior against one cannot say which is wrong, and
    its gate defines the world frame. With three or more every prior is judged, so the priors that
    agree outvote a wrong one, the first robot's too (the last prior left fixes the frame alone, so
    the leave-one-out test never rejects it)."""
    map: VoxelMapConfig = VoxelMapConfig()
    """The voxel map of every robot's keyed scans that the base station publishes."""
    association: AssociationConfig = AssociationConfig()
    """How the robots' landmarks are told to be one artifact or two."""
    report_min_observations: int = Field(2, ge=1, le=1_000_000)
    """An artifact is reported once seen this often: a single sighting is most often a false detection."""
    experiments: BaseExperiments = BaseExperiments()
    """For comparisons in the benchmarks, not for tuning: switches that turn off a saving of the base."""
    robots: list[str] | None = None
    """The robots a live base takes, as ``lamp base --robots`` names them (``NAME`` or ``NAME=PREFIX``).

    In order: a bare name gets the next free key prefix. Any other robot is refused; ``--robots``,
    given, wins; ``lamp run`` takes the robots its data holds."""

    @field_validator("robots")
    @classmethod
    def _robots_named(cls, value: list[str] | None) -> list[str] | None:
        if value is not None:
            if not value:
                raise ValueError("name at least one robot, or leave robots out")
            try:
                RobotRegistry.from_entries(value)
            except KeyFormatError as err:
                raise ValueError(str(err)) from None
        return value

    @model_validator(mode="after")
    def _local_map_short_of_the_odometry_neighbours(self) -> BaseConfig:
        _check_local_map(self.gicp, self.search)
        return self

    def with_second_opinion(self, shift_m: float | None) -> BaseConfig:
        """These settings with the verifier's second opinion from ``shift_m`` (None: none)."""
        return self.model_copy(
            update={"gicp": self.gicp.model_copy(update={"second_opinion_shift_m": shift_m})}
        )


class RobotConfig(_RenamedSettings):
    """Settings of one robot's LAMP (every section its own frozen model)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    RENAMED: ClassVar[dict[str, str]] = {
        "max_translation_sigma_m": "max_closure_sigma_m",
        "degeneracy": "odometry_degeneracy_share",
        "gicp.degeneracy": "gicp.closure_degeneracy_share",
        "gicp.ambiguity_shift_m": "gicp.second_opinion_shift_m",
        "incremental_pcm": "experiments.incremental_pcm",
        "revise_artifacts": "experiments.revise_artifacts",
    }
    """Old names (dotted paths) of settings that were renamed or moved, and their new ones."""

    node_spacing_m: float = Field(1.0, gt=0.0, le=10_000.0)
    """A pose node is added each time the fused odometry has travelled this far (m)."""
    node_rotation_deg: float = Field(30.0, gt=0.0, le=360.0)
    """A pose node is also added each time the robot has turned this much since the last one."""
    scan_tolerance: float = Field(0.75, gt=0.0, le=1.0)
    """A scan makes a node once this share of ``node_spacing_m`` has been travelled."""
    keyed_scan_returns: int = Field(45_000, ge=1, le=100_000_000)
    """A keyed scan gathers sweeps until it holds this many returns: its node's, then earlier ones.

    The earlier ones are the sweeps received since the previous node, in a row, newest first
    (``frontend.recent_sweeps``), each deskewed and moved into the node's frame by the odometry.
    A sweep goes into one keyed scan at most, so two consecutive keyed scans never share a return
    (their registration is the robot's check of its odometry and its model of a true match).
    A keyed scan keeps about 3,000 points (``scan_filter.target_points``); drawn from 15 returns
    each, its voxels are well filled whatever the lidar. One sweep of a 32-beam or denser spinning
    lidar holds more (57,000 to 130,000), a VLP-16's 28,000, a Livox Mid-360's 20,000 and a
    Mid-70's 10,000, whose rosette covers only part of its field in one sweep. Gathered, a Mid-70's
    consecutive keyed scans overlap as a dense lidar's do (0.85 to 0.93 against 0.53 to 0.63), and
    fewer true closures fail the overlap and convergence tests (docs/results.md). Only a recording
    with every sweep has sweeps in a row; a thinned one (``lamp simulate`` without ``full_rate``)
    gives each node one sweep."""
    keyed_scan_max_sweeps: int = Field(8, ge=1, le=1000)
    """At most this many sweeps make one keyed scan (1: each keyed scan is its node's sweep alone)."""
    sweep_period_s: float | None = Field(None, ge=0.0, le=10.0)
    """How long one lidar sweep lasts (s), for a bag's point clouds that carry no per-point times.

    A spinning lidar's sweep then gets them from its points' azimuths, to be deskewed
    (``runtime.untimed_sweeps``). None reads it from the clouds' rate when they come at most 0.25 s
    apart (every sweep); 0 never gives times (sweeps deskewed already)."""
    artifact_gate_m: float = Field(3.0, gt=0.0, le=10_000.0)
    """A detection within this distance of a landmark of the same class is that landmark."""
    max_closure_sigma_m: float | None = Field(0.5, gt=0.0, le=10_000.0)
    """Refuse a closure whose registration leaves a direction more uncertain than this (m; None: refuse none).

    A featureless corridor leaves one so. Kept with its stretched covariance, such a closure can be
    a metre or more off along the corridor while within its own sigma, false by the 1 m rule that
    counts a closure false. At half of that metre, two sigmas of an accepted closure stay inside it.
    The base station refuses at the same value (``BaseConfig.max_closure_sigma_m``); with the
    scale-free verifier closures this stretched are about one in a hundred accepted ones, so the
    refusal costs little recall."""
    odometry_sigma_scale: float = Field(1.0, gt=0.0, le=1e6)
    """The fused odometry's translation sigmas (and rotation sigmas, unless set apart) are multiplied by this.

    That is in the pose graph; ``odometry_rotation_sigma_scale`` gives the rotation its own. The
    sources' covariances assume white noise; slow errors (a visual scale drift, a wheel slip the
    fusion does not catch) make the true error larger. ``lamp run`` on a mission with ground truth
    measures the factor (``odometry_consistency.sigma_scale``); set it from a calibration mission."""
    odometry_self_calibration: bool = True
    """Multiply the sigmas of new odometry edges by the robot's own estimate of their honesty.

    The robot estimates, as it drives, the factors that would make its odometry's sigmas honest
    (``nodes.odometry_calibration``: its consecutive keyed-scan registrations over 20 m and its loop
    closures, no ground truth); they are in ``summary.json`` either way. With this on (the default:
    real drivers publish covariances that are zero, constant or wrong, and a user has no ground
    truth to find the factor by), each new odometry edge takes them instead of
    ``odometry_sigma_scale`` and ``odometry_rotation_sigma_scale``, which hold until the first
    estimate (after 20 m) and for a robot whose estimate has too little evidence. Off, those two
    factors hold throughout (for odometry whose sigmas are known to be right)."""
    odometry_rotation_sigma_scale: float | None = Field(None, gt=0.0, le=1e6)
    """The fused odometry's rotation sigmas are multiplied by this instead (None: by odometry_sigma_scale).

    The simulated sources claim too much rotation noise and too
    little translation noise (``odometry_consistency.rotation_sigma_scale``)."""
    association: AssociationConfig = AssociationConfig()
    """How the robot's landmarks are told to be one artifact or two."""
    artifact_min_observations: int = Field(2, ge=1, le=1_000_000)
    """An artifact is reported once seen this often (a single sighting is most often a false detection)."""
    prism_offset_m: tuple[OffsetM, OffsetM, OffsetM] = (0.0, 0.0, 0.4)
    """Where the total station's prism sits in the base frame."""
    lidar_mount: tuple[OffsetM, OffsetM, OffsetM, AngleDeg, AngleDeg, AngleDeg] = (
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    )
    """The lidar's pose in the base frame (``T_base_lidar``): x, y, z in metres, roll, pitch, yaw in degrees.

    As a URDF joint's origin: the angles are about the base's fixed x, y and z axes, in that
    order. Each sweep is moved into the base frame before it is deskewed, so keyed scans,
    registrations and the map are in the frame the odometry tracks; the range crop of
    ``scan_filter`` then counts from the base's origin."""
    total_station_sigma_m: float = Field(0.01, gt=0.0, le=1000.0)
    """The sigma (m, per axis) of a total-station fix of the robot's prism."""
    odometry_degeneracy_share: float = Field(0.0625, gt=0.0, lt=0.5)
    """A keyed scan's direction with less than this share of the normals that could hold it is degenerate.

    Which normals could: the walls' for a level direction, the floor's and ceiling's for the vertical
    (``loop_closure.verify.translation_observability``). The odometry fusion is told so, and stops
    trusting the lidar along it (a featureless corridor).
    0.0625 is the 0.05 of all normals it was on a VLP-16 (a fifth of them on floor and ceiling).
    A loop closure's registration has its own threshold, ``gicp.closure_degeneracy_share``: a pair
    of scans is judged, not one, and what follows is a stretched covariance, not a distrusted source."""
    prepared_cache: int = Field(200, ge=2, le=1_000_000)
    """Keyed scans kept ready for GICP (the rest are prepared again when a candidate needs them)."""
    optimize_on_board: bool = True
    """Solve the robot's own graph on board (False: only the base station solves)."""
    inline_solve: bool = True
    """Solve inside ``step`` (replay); False offers each due solve as a job for a worker (``solve_job``)."""
    solve_period_s: float = Field(20.0, ge=0.0, le=86_400.0)
    """New absolute information (fixes, ranges) is folded in at most this often; a closure at once."""
    fusion: FusionConfig = FusionConfig()
    """The fusion of the robot's odometry sources, with their failure detection."""
    scan_filter: ScanFilterConfig = ScanFilterConfig()
    """How a lidar sweep is cropped, cleaned and downsampled into a keyed scan."""
    search: SearchConfig = SearchConfig()
    """The robot's search for loop-closure candidates within its own graph."""
    gicp: GicpConfig = GicpConfig()
    """The robot's loop-closure verifier (GICP between two keyed scans)."""
    robust: RobustConfig = RobustConfig(solver=SolverConfig(init="given"))
    """The robust back-end of the robot's solves."""

    imu_mount: tuple[AngleDeg, AngleDeg, AngleDeg] = (0.0, 0.0, 0.0)
    """The IMU's orientation in the base frame (``R_base_imu``): roll, pitch, yaw in degrees (as lidar_mount).

    Each reading's angular rate and specific force are turned into the base frame
    (its position does not matter to the gyro, and the robot uses the accelerometer only standing
    still)."""

    experiments: RobotExperiments = RobotExperiments()
    """For comparisons in the benchmarks, not for tuning: switches that turn off a saving of the robots."""

    @model_validator(mode="after")
    def _local_map_short_of_the_odometry_neighbours(self) -> RobotConfig:
        _check_local_map(self.gicp, self.search)
        return self

    @field_validator("lidar_mount", "imu_mount")
    @classmethod
    def _finite_mount(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not all(math.isfinite(v) for v in value):
            raise ValueError(f"a sensor mount must be finite numbers, got {value}")
        return value

    def T_base_lidar(self) -> FloatArray:
        """The lidar's pose in the base frame as a 4x4 matrix (``lidar_mount``)."""
        T = np.eye(4)
        T[:3, :3] = _rotation(self.lidar_mount[3:])
        T[:3, 3] = self.lidar_mount[:3]
        return T

    def R_base_imu(self) -> FloatArray:
        """The IMU's orientation in the base frame as a 3x3 matrix (``imu_mount``)."""
        return _rotation(self.imu_mount)

    @property
    def rotation_sigma_scale(self) -> float:
        """The factor the rotation sigmas are multiplied by (``odometry_rotation_sigma_scale``)."""
        return self.odometry_rotation_sigma_scale or self.odometry_sigma_scale


def _rotation(rpy_deg: tuple[float, ...]) -> FloatArray:
    """Roll, pitch, yaw in degrees about fixed x, y, z axes (a URDF origin's rpy) as a rotation matrix."""
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix(), dtype=float)
