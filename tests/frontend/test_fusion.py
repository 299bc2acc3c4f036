"""Odometry fusion on a simulated mission: accuracy in and out of the featureless corridor, honest
covariances, per-source failure detection against the simulator's ground truth, standing still,
silent sources and outages, scan degeneracy, bad input, covariance composition and determinism."""

from __future__ import annotations

import copy
import dataclasses
import itertools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
import pytest

from openlamp.core import lie
from openlamp.core.messages import ODOMETRY_SOURCES, Imu, Odometry
from openlamp.core.noise import compose_covariance
from openlamp.frontend.fusion import (
    GRAVITY_M_S2,
    FusedIncrement,
    FusionConfig,
    OdometryFusion,
    bracket,
    check_ready,
    median,
    median_rows,
)
from openlamp.sim.mission import Mission, RobotTruth
from openlamp.sim.world import World, near_featureless

pytestmark = pytest.mark.slow

SEED = 3
ROBOT = "alpha"
MOVING_M = 0.02
"""A tick whose true motion is shorter than this is left out of the per-metre statistics."""

Message = Odometry | Imu


@dataclass
class Run:
    fusion: OdometryFusion
    ticks: list[FusedIncrement]
    lag_s: float = 0.0
    """Longest wait, in stream time, from the newest message to the end of the last tick out."""


def run(
    messages: Iterable[Message],
    fusion: OdometryFusion | None = None,
    before: Callable[[OdometryFusion, Message], None] | None = None,
) -> Run:
    """Feed the messages in order, advancing the clock after each, then flush."""
    fusion = fusion or OdometryFusion()
    ticks: list[FusedIncrement] = []
    lag = 0.0
    for m in messages:
        if before is not None:
            before(fusion, m)
        if isinstance(m, Odometry):
            fusion.add_odometry(m)
        else:
            fusion.add_imu(m)
        ticks.extend(fusion.advance(m.stamp))
        if ticks:
            lag = max(lag, m.stamp - ticks[-1].end)
    ticks.extend(fusion.advance(float("inf")))
    return Run(fusion, ticks, lag)


def same(a: Sequence[FusedIncrement], b: Sequence[FusedIncrement]) -> bool:
    """Whether two runs gave exactly the same increments."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if (x.start, x.end, x.used, x.failures, x.stationary) != (
            y.start,
            y.end,
            y.used,
            y.failures,
            y.stationary,
        ):
            return False
        if not (np.array_equal(x.T, y.T) and np.array_equal(x.covariance, y.covariance)):
            return False
    return True


def relative(stamps: np.ndarray, poses: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """The motion T_start_end of an interpolated pose history over each [start, end]."""
    a = lie.interpolate(stamps, poses, start)
    b = lie.interpolate(stamps, poses, end)
    return lie.inverse(a) @ b


def overlapping(start: np.ndarray, end: np.ndarray, episodes: list[tuple[float, float]], margin: float = 0.0):
    """Which ticks [start, end] overlap an episode widened by ``margin`` seconds on each side."""
    mask = np.zeros(len(start), dtype=bool)
    for a, b in episodes:
        mask |= (end > a - margin) & (start < b + margin)
    return mask


def compose(increments: np.ndarray) -> np.ndarray:
    """Chain increments into poses, starting at the identity."""
    poses = [np.eye(4)]
    for T in increments:
        poses.append(poses[-1] @ T)
    return np.array(poses)


@pytest.fixture(scope="module")
def mission(one_robot_360s: Mission) -> Mission:
    """One robot for six minutes: out through the featureless entrance corridor (lidar slips), round
    part of the network (visual tracking losses, wheel slips, turns) and back through the corridor."""
    return one_robot_360s


@pytest.fixture(scope="module")
def world(mission: Mission) -> World:
    return mission.world


@pytest.fixture(scope="module")
def truth(mission: Mission) -> RobotTruth:
    return mission.robots[ROBOT]


@pytest.fixture(scope="module")
def stream(mission: Mission) -> list[Message]:
    """The robot's odometry and IMU, in time order, as the bag has them."""
    return [m for m in mission.messages(workers=0) if isinstance(m, Odometry | Imu) and m.robot == ROBOT]


@pytest.fixture(scope="module")
def fused(stream: list[Message]) -> Run:
    return run(stream)


@dataclass
class Ticks:
    """Per-tick arrays of one run, with what the truth and each source alone say about every tick."""

    start: np.ndarray
    end: np.ndarray
    T: np.ndarray
    covariance: np.ndarray
    truth: np.ndarray  # true T_start_end
    sources: dict[str, np.ndarray]  # each source's own T_start_end
    distance: np.ndarray  # true travel in the tick
    corridor: np.ndarray  # the tick is in the featureless corridor


@pytest.fixture(scope="module")
def ticks(fused: Run, stream: list[Message], truth: RobotTruth, world: World) -> Ticks:
    start = np.array([t.start for t in fused.ticks])
    end = np.array([t.end for t in fused.ticks])
    gt = relative(truth.trajectory.stamps, truth.trajectory.poses, start, end)
    sources = {}
    for source in ODOMETRY_SOURCES:
        mine = [m for m in stream if isinstance(m, Odometry) and m.source == source]
        stamps = np.array([m.stamp for m in mine])
        poses = np.array([m.T_odom_base for m in mine])
        sources[source] = relative(stamps, poses, start, end)
    middle = lie.interpolate(truth.trajectory.stamps, truth.trajectory.poses, 0.5 * (start + end))
    return Ticks(
        start,
        end,
        np.array([t.T for t in fused.ticks]),
        np.array([t.covariance for t in fused.ticks]),
        gt,
        sources,
        np.linalg.norm(gt[:, :3, 3], axis=1),
        near_featureless(middle[:, :2, 3], world.segments),
    )


def flagged(fused: Run, source: str) -> np.ndarray:
    return np.array([source in t.failures for t in fused.ticks])


# ----------------------------------------------------------------------------------------- the run


def test_the_run_covers_the_mission_tick_by_tick(fused: Run, truth: RobotTruth) -> None:
    ticks = fused.ticks
    tick_s = fused.fusion.config.tick_s
    assert ticks[0].start == truth.trajectory.stamps[0]
    assert all(b.start == a.end for a, b in itertools.pairwise(ticks))
    np.testing.assert_allclose([t.end - t.start for t in ticks], tick_s, atol=1e-6)
    assert truth.trajectory.stamps[-1] - tick_s <= ticks[-1].end <= truth.trajectory.stamps[-1]
    assert fused.fusion.ticks == len(ticks) and not fused.fusion.rejected
    # Streaming keeps up: a tick comes out at most the silence timeout after its end.
    assert fused.lag_s <= fused.fusion.config.silence_s + tick_s
    for t in ticks:
        check_ready(t)
    assert fused.fusion.advance(float("inf")) == []  # flushed: nothing more, and it returns


# ---------------------------------------------------------------------------------------- accuracy


def _per_metre(ticks: Ticks, translations: np.ndarray) -> tuple[float, float]:
    """Summed translation error per metre of true travel, in the corridor and elsewhere."""
    error = np.linalg.norm(translations - ticks.truth[:, :3, 3], axis=1)
    inside = ticks.corridor
    return (
        float(error[inside].sum() / ticks.distance[inside].sum()),
        float(error[~inside].sum() / ticks.distance[~inside].sum()),
    )


def test_fusion_beats_the_slipping_lidar_in_the_corridor_and_the_best_source_elsewhere(ticks: Ticks) -> None:
    assert ticks.distance[ticks.corridor].sum() > 100.0  # out and back through the corridor
    assert ticks.distance[~ticks.corridor].sum() > 200.0
    single = {s: _per_metre(ticks, T[:, :3, 3]) for s, T in ticks.sources.items()}
    naive = _per_metre(ticks, np.mean([T[:, :3, 3] for T in ticks.sources.values()], axis=0))
    fused = _per_metre(ticks, ticks.T[:, :3, 3])
    # The lidar under-runs the corridor by a third to a half: it is by far the worst source there.
    assert single["lidar"][0] > 2.0 * max(single["visual"][0], single["wheel"][0])
    assert fused[0] * 3.0 <= single["lidar"][0]
    assert fused[0] < naive[0]
    assert fused[0] < min(single["visual"][0], single["wheel"][0])
    assert fused[1] <= 1.2 * min(err for _, err in single.values())


def test_fusion_drifts_little_through_the_corridor_where_the_lidar_loses_tens_of_metres(
    ticks: Ticks, truth: RobotTruth
) -> None:
    # The end of the first lidar failure episode is where the robot leaves the corridor.
    exit_s = truth.failures["lidar"][0][1]
    k = int(np.searchsorted(ticks.end, exit_s))
    travel = float(ticks.distance[: k + 1].sum())
    assert travel > 50.0
    true = compose(ticks.truth[: k + 1])[-1, :3, 3]
    fused = float(np.linalg.norm(compose(ticks.T[: k + 1])[-1, :3, 3] - true))
    lidar = float(np.linalg.norm(compose(ticks.sources["lidar"][: k + 1])[-1, :3, 3] - true))
    assert lidar > 0.2 * travel
    assert fused < 0.05 * travel
    assert fused * 5.0 < lidar


# -------------------------------------------------------------------------------------- covariance


def test_fused_covariances_are_symmetric_positive_definite(ticks: Ticks) -> None:
    np.testing.assert_array_equal(ticks.covariance, np.swapaxes(ticks.covariance, 1, 2))
    assert np.all(np.linalg.eigvalsh(ticks.covariance) > 0.0)


def test_the_fused_covariance_is_longer_along_the_corridor_axis_inside_the_corridor(ticks: Ticks) -> None:
    moving = ticks.distance > MOVING_M
    per_metre = ticks.covariance[:, 3, 3] / np.maximum(ticks.distance, 1e-9)  # body x, GTSAM index 3
    inside = float(np.median(per_metre[moving & ticks.corridor]))
    outside = float(np.median(per_metre[moving & ~ticks.corridor]))
    assert inside > 1.2 * outside


def test_the_fused_covariance_is_honest_in_and_out_of_the_corridor(ticks: Ticks) -> None:
    error = lie.log(lie.inverse(ticks.truth) @ ticks.T)
    z = error[:, 3] / np.sqrt(ticks.covariance[:, 3, 3])
    moving = ticks.distance > MOVING_M
    for region in (ticks.corridor, ~ticks.corridor):
        assert np.mean(np.abs(z[moving & region]) < 3.0) > 0.95


def test_failing_sources_are_named_in_the_corridor_and_in_visual_and_wheel_episodes(
    fused: Run, ticks: Ticks, truth: RobotTruth
) -> None:
    failing = np.array([bool(t.failures) for t in fused.ticks])
    assert np.any(failing & ticks.corridor)
    for source in ("visual", "wheel"):
        assert np.any(failing & overlapping(ticks.start, ticks.end, truth.failures[source]))
    for t in fused.ticks:
        bad = set(t.failures) & set(t.used)
        # A failing source is used only as the last resort: alone, when no source is healthy.
        if bad:
            assert len(t.used) == 1 and set(t.failures) == set(ODOMETRY_SOURCES), t


# ------------------------------------------------------------------------------- failure detection


def test_visual_tracking_losses_are_caught_and_the_lost_source_is_not_used(
    fused: Run, ticks: Ticks, truth: RobotTruth
) -> None:
    episodes = truth.failures["visual"]
    assert episodes
    true = overlapping(ticks.start, ticks.end, episodes)
    caught = flagged(fused, "visual")
    assert np.mean(caught[true]) >= 0.7
    used = np.array(["visual" in t.used for t in fused.ticks])
    assert np.mean(~used[true]) >= 0.9
    for a, b in episodes:
        assert np.any(caught & overlapping(ticks.start, ticks.end, [(a, b)]))


def test_most_visual_flags_are_at_a_true_tracking_loss(fused: Run, ticks: Ticks, truth: RobotTruth) -> None:
    near = overlapping(ticks.start, ticks.end, truth.failures["visual"], margin=1.0)
    caught = flagged(fused, "visual")
    assert np.mean(near[caught]) >= 0.6


def test_healthy_sources_agree_with_the_gyro_in_turns(fused: Run, ticks: Ticks, truth: RobotTruth) -> None:
    anything = np.zeros(len(ticks.start), dtype=bool)
    for episodes in truth.failures.values():
        anything |= overlapping(ticks.start, ticks.end, episodes, margin=1.0)
    healthy = ~anything
    assert healthy.sum() > 1000
    rotation = np.array(
        [any(reason.startswith("rotation") for reason in t.failures.values()) for t in fused.ticks]
    )
    # The simulated sources never err in rotation beyond their noise: any such flag is a false alarm.
    assert np.mean(rotation[healthy]) <= 0.01


def _after_visual_recovery(ticks: Ticks, truth: RobotTruth) -> np.ndarray:
    """Ticks in the 2 s after a visual tracking loss ends (the stall is still in the window)."""
    recovered = [(b, b + 2.0) for _, b in truth.failures["visual"]]
    return overlapping(ticks.start, ticks.end, recovered)


def test_wheel_slips_are_caught_at_least_once_each_and_rarely_by_mistake(
    fused: Run, ticks: Ticks, truth: RobotTruth
) -> None:
    episodes = truth.failures["wheel"]
    assert len(episodes) >= 3
    caught = flagged(fused, "wheel")
    for a, b in episodes:
        assert np.any(caught & overlapping(ticks.start, ticks.end, [(a, b)]))
    # A slip over-counts 10-40 % of a 1-3 s stretch: a few centimetres a tick, inside the tick gate
    # (floor + 6 % + 4 sigma, and the wheel's sigma is inflated by its poor z), so only the 1 s window
    # catches it, late in the episode. A tenth of the slipping ticks is what that can give.
    true = overlapping(ticks.start, ticks.end, episodes)
    assert np.mean(caught[true]) >= 0.1
    near = overlapping(ticks.start, ticks.end, episodes, margin=1.0)
    elsewhere = caught & ~_after_visual_recovery(ticks, truth)
    assert elsewhere.sum() > 10
    assert np.mean(near[elsewhere]) >= 0.9


@pytest.mark.xfail(
    reason=(
        "known: the window median counts sources already flagged, so a stalled visual and a "
        "slipping lidar can outvote a healthy wheel (fusion._disagrees)"
    ),
    strict=True,
)
def test_a_visual_recovery_does_not_get_the_healthy_wheel_flagged(
    fused: Run, ticks: Ticks, truth: RobotTruth
) -> None:
    near = overlapping(ticks.start, ticks.end, truth.failures["wheel"], margin=1.0)
    wrong = flagged(fused, "wheel") & ~near & _after_visual_recovery(ticks, truth)
    assert not np.any(wrong)


# ------------------------------------------------------------------------------------ standing still


def test_the_dwell_at_the_gate_is_standing_still(
    fused: Run, ticks: Ticks, truth: RobotTruth, mission: Mission
) -> None:
    config = fused.fusion.config
    dwell_s = mission.config.dwell_s
    leave = truth.trajectory.stamps[0] + dwell_s
    dwell = [t for t in fused.ticks if t.end <= leave + 1e-6]
    assert len(dwell) >= round(dwell_s / config.tick_s) - 1
    for t in dwell:
        assert t.stationary and t.used == ()
        np.testing.assert_array_equal(t.T, np.eye(4))
        assert np.sqrt(t.covariance[3, 3]) <= config.stationary_sigma_m
    stationary = np.array([t.stationary for t in fused.ticks])
    assert np.all(ticks.distance[stationary] < 0.01)


def test_driving_straight_at_constant_speed_is_not_standing_still(
    fused: Run, ticks: Ticks, stream: list[Message]
) -> None:
    config = fused.fusion.config
    imu = [m for m in stream if isinstance(m, Imu)]
    stamps = np.array([m.stamp for m in imu])
    gyro = np.linalg.norm([m.gyro for m in imu], axis=1)
    accel = np.abs(np.linalg.norm([m.accel for m in imu], axis=1) - GRAVITY_M_S2)
    lo = np.searchsorted(stamps, ticks.start - 0.02)
    hi = np.searchsorted(stamps, ticks.end)
    # The ticks where the IMU alone reads rest: no turn, specific force = gravity ...
    at_rest = np.array(
        [
            b > a + 1
            and np.all(gyro[a:b] < config.stationary_gyro_rad_s)
            and np.all(accel[a:b] < config.stationary_accel_m_s2)
            for a, b in zip(lo, hi, strict=True)
        ]
    )
    cruising = at_rest & (ticks.distance > 0.1)  # ... while the robot drives on
    assert cruising.sum() > 100
    stationary = np.array([t.stationary for t in fused.ticks])
    assert not np.any(stationary[cruising])
    assert np.all(np.linalg.norm(ticks.T[cruising, :3, 3], axis=1) > 0.05)


# ------------------------------------------------------------------------------------------ silence


def test_a_source_that_stops_is_flagged_silent_and_the_others_carry_on(
    fused: Run, stream: list[Message], truth: RobotTruth
) -> None:
    t0 = truth.trajectory.stamps[0]
    cut, stop = t0 + 100.0, t0 + 150.0
    piece = [m for m in stream if m.stamp < stop]
    quiet = [m for m in piece if not (isinstance(m, Odometry) and m.source == "visual" and m.stamp > cut)]
    got = run(quiet)
    config = got.fusion.config
    ticks = got.ticks
    assert all(b.start == a.end for a, b in itertools.pairwise(ticks))
    assert ticks[-1].end >= piece[-1].stamp - config.tick_s
    assert got.lag_s <= config.silence_s + config.tick_s  # it did not wait for visual for ever
    before = [t for t in ticks if t.end <= cut - 2.0]
    assert same(before, fused.ticks[: len(before)])
    after = [t for t in ticks if t.start > cut + config.silence_s]
    assert len(after) > 400
    for t in after:
        assert t.failures.get("visual") == "silent" and "visual" not in t.used
        assert t.used and set(t.used) <= {"lidar", "wheel"}
    assert np.mean(["lidar" in t.used and "wheel" in t.used for t in after]) > 0.9


@dataclass
class Outage:
    start: float
    end: float
    messages: list[Message]
    during: list[list[FusedIncrement]]
    paused: OdometryFusion
    """A copy of the fusion at the end of the outage, before any data came back."""
    back: list[Message]
    tail: list[FusedIncrement]
    result: Run


@pytest.fixture(scope="module")
def outage(stream: list[Message], truth: RobotTruth) -> Outage:
    """Feed up to a 20 s outage of every source, tick the clock through it, then feed the rest."""
    t0 = truth.trajectory.stamps[0]
    start, end = t0 + 100.0, t0 + 120.0
    messages = [m for m in stream if m.stamp < t0 + 150.0 and not start <= m.stamp < end]
    fusion = OdometryFusion()
    head = run([m for m in messages if m.stamp < start], fusion)  # ends with advance(inf)
    during = [fusion.advance(now) for now in np.arange(start, end, 0.5)]
    during.append(fusion.advance(1e12))
    paused = copy.deepcopy(fusion)
    back = [m for m in messages if m.stamp >= end]
    tail = run(back, fusion).ticks
    return Outage(start, end, messages, during, paused, back, tail, Run(fusion, head.ticks + tail))


def test_when_every_source_is_absent_advance_returns_and_resumes_when_data_returns(outage: Outage) -> None:
    assert outage.during == [[]] * len(outage.during)  # nothing to say, and it said nothing
    ticks = outage.result.ticks
    assert all(b.start == a.end for a, b in itertools.pairwise(ticks))
    assert ticks[-1].end >= outage.messages[-1].stamp - outage.result.fusion.config.tick_s
    resumed = [t for t in ticks if t.start > outage.end + 2.0]
    assert len(resumed) > 200
    assert np.mean([set(t.used) == set(ODOMETRY_SOURCES) for t in resumed]) > 0.9
    assert not any(reason == "silent" for t in resumed for reason in t.failures.values())


@pytest.mark.xfail(
    reason=(
        "known: after an outage of every source, the first source back makes the others "
        "'silent' (fusion.advance), so equal-stamp order decides"
    ),
    strict=True,
)
def test_after_an_outage_the_order_of_simultaneous_messages_does_not_matter(outage: Outage) -> None:
    resume = outage.back[0].stamp
    first = [m for m in outage.back if m.stamp == resume]
    assert {m.source for m in first if isinstance(m, Odometry)} == set(ODOMETRY_SOURCES)
    reordered = first[::-1] + outage.back[len(first) :]
    other = run(reordered, copy.deepcopy(outage.paused)).ticks
    gap = [t.start < resume for t in outage.tail]
    assert sum(gap) > 100
    assert [t.used for t in other] == [t.used for t in outage.tail]
    assert same(other, outage.tail)


# --------------------------------------------------------------------------------------- degeneracy


@dataclass
class Degenerate:
    at: float
    plain: Run
    weak: Run
    start: np.ndarray
    sources: dict[str, np.ndarray]
    distance: np.ndarray


@pytest.fixture(scope="module")
def degenerate(stream: list[Message], ticks: Ticks, truth: RobotTruth) -> Degenerate:
    """Out in the network (where the lidar is the best source), the lidar is told x is unobservable."""
    t0 = truth.trajectory.stamps[0]
    at = t0 + 80.0
    piece = [m for m in stream if m.stamp < t0 + 120.0]
    told: list[bool] = []

    def tell(fusion: OdometryFusion, m: Message) -> None:
        if not told and m.stamp >= at - 5.0:
            fusion.set_degeneracy(at, np.array([[1.0, 0.0, 0.0]]))
            told.append(True)

    plain, weak = run(piece), run(piece, before=tell)
    n = len(weak.ticks)
    np.testing.assert_array_equal([t.start for t in weak.ticks], ticks.start[:n])
    return Degenerate(
        at,
        plain,
        weak,
        ticks.start[:n],
        {s: T[:n] for s, T in ticks.sources.items()},
        ticks.distance[:n],
    )


def test_a_degenerate_lidar_axis_leaves_the_fused_x_to_the_other_sources(degenerate: Degenerate) -> None:
    d = degenerate
    assert len(d.plain.ticks) == len(d.weak.ticks)
    before = [t for t in d.weak.ticks if t.start < d.at]
    assert same(before, d.plain.ticks[: len(before)])
    after = (d.start >= d.at) & (d.distance > 0.05)
    assert after.sum() > 200
    vx, wx, lx = (d.sources[s][:, 0, 3] for s in ("visual", "wheel", "lidar"))
    lo, hi = np.minimum(vx, wx) - 1e-4, np.maximum(vx, wx) + 1e-4

    def x(r: Run) -> np.ndarray:
        return np.array([t.T[0, 3] for t in r.ticks])

    def between(r: Run) -> float:
        return float(np.mean(((x(r) >= lo) & (x(r) <= hi))[after]))

    assert between(d.weak) >= 0.95
    assert between(d.plain) < between(d.weak)
    assert np.median(np.abs(x(d.weak) - lx)[after]) > np.median(np.abs(x(d.plain) - lx)[after])


def test_a_degenerate_lidar_axis_keeps_the_lidar_for_the_other_axes(degenerate: Degenerate) -> None:
    d = degenerate
    # The ticks after the degeneracy in which the lidar was used when nobody said a word about it.
    pairs = [
        (p, w)
        for p, w in zip(d.plain.ticks, d.weak.ticks, strict=True)
        if w.start >= d.at and "lidar" in p.used
    ]
    assert len(pairs) > 200
    assert np.mean(["lidar" in w.used and "lidar" not in w.failures for _, w in pairs]) >= 0.9


def test_no_tick_claims_more_translation_error_than_the_robot_could_travel(
    degenerate: Degenerate, stream: list[Message], truth: RobotTruth
) -> None:
    # A robot left with its lidar alone, told from 80 s on that x is free: the lidar's x sigma per
    # tick is then 5 m, "anywhere within metres" in 0.1 s. The robot's top speed holds it.
    config = FusionConfig()
    bound = config.max_speed_m_s * config.tick_s
    t0 = truth.trajectory.stamps[0]
    alone = [
        m for m in stream if m.stamp < t0 + 120.0 and not (isinstance(m, Odometry) and m.source != "lidar")
    ]
    told: list[bool] = []

    def tell(fusion: OdometryFusion, m: Message) -> None:
        if not told and m.stamp >= degenerate.at - 5.0:
            fusion.set_degeneracy(degenerate.at, np.array([[1.0, 0.0, 0.0]]))
            told.append(True)

    def widest(r: Run) -> np.ndarray:
        return np.array([np.linalg.eigvalsh(t.covariance[3:, 3:]).max() for t in r.ticks]) ** 0.5

    bounded = run(alone, before=tell)
    told.clear()
    unbounded = run(alone, OdometryFusion(FusionConfig(max_speed_m_s=1e6)), before=tell)
    assert widest(bounded).max() <= bound * (1 + 1e-9)
    wide = widest(unbounded) > bound
    assert wide.sum() > 200  # every moving tick after 80 s: the bound did something ...
    for t, u, w in zip(bounded.ticks, unbounded.ticks, wide, strict=True):
        np.testing.assert_array_equal(t.T, u.T)
        if not w:  # ... and only where a tick was wider than it
            np.testing.assert_array_equal(t.covariance, u.covariance)
        else:
            np.testing.assert_allclose(t.covariance[:3, :3], u.covariance[:3, :3])  # rotation kept
            assert np.all(np.linalg.eigvalsh(t.covariance) > 0)
    assert widest(degenerate.weak).max() <= bound * (1 + 1e-9)  # with every source, too


# ---------------------------------------------------------------------------------------- bad input


def _bad(m: Message, last: dict[str, float]) -> list[tuple[Message, str]]:
    """Malformed messages to slip in after ``m``, each with the reason it must be rejected for."""
    robot, stamp = m.robot, m.stamp
    good_cov = np.diag(np.full(6, 1e-4))
    nan_pose = np.eye(4)
    nan_pose[0, 3] = np.nan
    negative = good_cov.copy()
    negative[3, 3] = -1e-4
    out: list[tuple[Message, str]] = [
        (Odometry(robot, stamp, "lidar", nan_pose, good_cov), "lidar: non-finite pose"),
        (Odometry(robot, float("nan"), "lidar", np.eye(4), good_cov), "lidar: non-finite pose"),
        (Odometry(robot, stamp, "lidar", np.eye(3), good_cov), "lidar: non-finite pose"),  # not 4x4
        (Odometry(robot, stamp, "visual", np.eye(4), np.eye(5)), "visual: bad covariance"),
        (Odometry(robot, stamp, "visual", np.eye(4), np.full((6, 6), np.nan)), "visual: bad covariance"),
        (Odometry(robot, stamp, "wheel", np.eye(4), negative), "wheel: bad covariance"),
        (Odometry(robot, stamp, "sonar", np.eye(4), good_cov), "unknown source sonar"),
        (
            Imu(robot, stamp, np.array([0.0, np.nan, 0.0]), np.array([0.0, 0.0, 9.8])),
            "imu: non-finite reading",
        ),
        (Imu(robot, stamp, np.zeros(3), np.array([np.inf, 0.0, 9.8])), "imu: non-finite reading"),
    ]
    if "lidar" in last:
        for late in (last["lidar"], last["lidar"] - 0.05):
            out.append(
                (
                    Odometry(robot, late, "lidar", np.eye(4), good_cov),
                    "lidar: stamp not after the previous one",
                )
            )
    if "imu" in last:
        out.append(
            (
                Imu(robot, last["imu"], np.zeros(3), np.array([0.0, 0.0, 9.8])),
                "imu: stamp not after the previous one",
            )
        )
    return out


def test_bad_messages_are_rejected_counted_and_change_nothing(
    stream: list[Message], truth: RobotTruth
) -> None:
    t0 = truth.trajectory.stamps[0]
    piece = [m for m in stream if m.stamp < t0 + 40.0]
    clean = run(piece)
    fusion = OdometryFusion()
    expected: dict[str, int] = {}
    ticks: list[FusedIncrement] = []
    last: dict[str, float] = {}

    def offer(m: Message) -> bool:
        return fusion.add_odometry(m) if isinstance(m, Odometry) else fusion.add_imu(m)

    for k, m in enumerate(piece):
        if k == 0:  # before the very first message: a rejected message must not start the clock
            bad = _bad(dataclasses.replace(m, stamp=m.stamp - 1.0), {})
        else:
            bad = _bad(m, last) if k % 997 == 0 else []
        for b, why in bad[: len(bad) // 2]:
            assert offer(b) is False, why
            expected[why] = expected.get(why, 0) + 1
        assert offer(m) is True
        last["imu" if isinstance(m, Imu) else m.source] = m.stamp
        for b, why in bad[len(bad) // 2 :]:
            assert offer(b) is False, why
            expected[why] = expected.get(why, 0) + 1
        ticks.extend(fusion.advance(m.stamp))
    ticks.extend(fusion.advance(float("inf")))
    assert sum(expected.values()) > 50
    assert fusion.rejected == expected
    assert same(ticks, clean.ticks)


def test_a_non_finite_degeneracy_is_rejected(stream: list[Message]) -> None:
    fusion = OdometryFusion()
    fusion.set_degeneracy(stream[0].stamp, np.array([[np.nan, 0.0, 0.0]]))
    assert fusion.rejected == {"degeneracy: non-finite direction": 1}
    piece = stream[:3000]
    assert same(run(piece, fusion).ticks, run(piece).ticks)


# ------------------------------------------------------------------------------ covariance algebra


def _random_pose(rng: np.random.Generator, angle: float, distance: float) -> np.ndarray:
    axis = rng.normal(size=3)
    offset = rng.normal(size=3)
    xi = np.r_[angle * axis / np.linalg.norm(axis), distance * offset / np.linalg.norm(offset)]
    return np.asarray(gtsam.Pose3.Expmap(xi).matrix())


def _random_covariance(rng: np.random.Generator, sigma_rad: float, sigma_m: float) -> np.ndarray:
    scale = np.r_[np.full(3, sigma_rad), np.full(3, sigma_m)]
    root = rng.normal(size=(6, 6)) * scale[:, None]
    return root @ root.T / 6.0 + np.diag((0.3 * scale) ** 2)


def test_compose_covariance_matches_monte_carlo() -> None:
    rng = np.random.default_rng(SEED)
    T_a, T_b = _random_pose(rng, 0.4, 3.0), _random_pose(rng, 1.0, 2.0)
    cov_a, cov_b = _random_covariance(rng, 0.02, 0.05), _random_covariance(rng, 0.01, 0.03)
    n = 20_000
    draws_a = rng.multivariate_normal(np.zeros(6), cov_a, n)
    draws_b = rng.multivariate_normal(np.zeros(6), cov_b, n)
    mean = gtsam.Pose3(T_a @ T_b)
    pa, pb = gtsam.Pose3(T_a), gtsam.Pose3(T_b)
    errors = np.array(
        [
            gtsam.Pose3.Logmap(
                mean.between(pa.compose(gtsam.Pose3.Expmap(da)).compose(pb.compose(gtsam.Pose3.Expmap(db))))
            )
            for da, db in zip(draws_a, draws_b, strict=True)
        ]
    )
    sample = np.cov(errors.T)
    predicted = compose_covariance(cov_a, T_b, cov_b)
    diag = np.diag(predicted)
    # Standard error of each entry of a sample covariance of a Gaussian.
    stderr = np.sqrt((np.outer(diag, diag) + predicted**2) / n)
    assert np.all(np.abs(sample - predicted) < 5.0 * stderr)
    # The check has the power to see a missing transport of cov_a into T_b's frame.
    assert np.any(np.abs(sample - (cov_a + cov_b)) > 5.0 * stderr)


def test_compose_covariance_of_an_identity_step_adds() -> None:
    rng = np.random.default_rng(SEED + 1)
    a, b = _random_covariance(rng, 0.01, 0.02), _random_covariance(rng, 0.02, 0.01)
    np.testing.assert_allclose(compose_covariance(a, np.eye(4), b), a + b, atol=1e-15)


# ------------------------------------------------------------------------------------- determinism


def test_the_same_stream_gives_the_same_increments(fused: Run, stream: list[Message]) -> None:
    again = run(stream)
    assert same(again.ticks, fused.ticks)
    assert again.fusion.failing_ticks == fused.fusion.failing_ticks


def test_the_config_is_used(stream: list[Message]) -> None:
    piece = stream[:6000]
    coarse = run(piece, OdometryFusion(FusionConfig(tick_s=0.2)))
    fine = run(piece)
    assert len(fine.ticks) in range(2 * len(coarse.ticks) - 1, 2 * len(coarse.ticks) + 2)
    np.testing.assert_allclose([t.end - t.start for t in coarse.ticks], 0.2, atol=1e-6)


# ------------------------------------------------------------ the fast paths against plain versions


def test_the_medians_are_numpys_bit_for_bit() -> None:
    rng = np.random.default_rng(SEED)
    for n in (1, 2, 3, 4, 5):
        for _ in range(200):
            values = rng.normal(size=n).tolist()
            assert median(values) == float(np.median(values))
            rows = rng.normal(size=(n, 3))
            np.testing.assert_array_equal(median_rows(rows), np.median(rows, axis=0))


def test_bracketing_a_time_locates_it_as_lie_interpolate_does() -> None:
    rng = np.random.default_rng(SEED)
    stamps = (1.7e9 + np.cumsum(rng.uniform(0.005, 0.05, 40))).tolist()
    poses = np.array([_random_pose(rng, 0.3, 1.0) for _ in stamps])
    for _ in range(300):
        lo = int(rng.integers(0, 35))
        hi = lo + int(rng.integers(2, 6))
        t = float(rng.uniform(stamps[lo] - 0.01, stamps[hi - 1] + 0.01))
        if rng.random() < 0.2:
            t = stamps[int(rng.integers(lo, hi))]  # exactly at a stamp
        k, f = bracket(stamps, lo, hi, t)
        expected = lie.interpolate(np.array(stamps[lo:hi]), poses[lo:hi], np.array([t]))
        np.testing.assert_array_equal(
            lie.interpolate_between(poses[k : k + 1], poses[k + 1 : k + 2], np.array([f])), expected
        )


def _plain_increment(
    fusion: OdometryFusion, source: str, start: float, end: float
) -> tuple[np.ndarray, np.ndarray]:
    """One source's motion over a tick, the plain way: lie.interpolate over the window of its history
    and the sum of its increment covariances weighted by their overlap with the tick."""
    h = fusion._history[source]
    lo = max(0, int(np.searchsorted(h.stamps, start)) - 1)
    hi = min(len(h.stamps), int(np.searchsorted(h.stamps, end)) + 1)
    a, b = lie.interpolate(np.array(h.stamps[lo:hi]), np.array(h.poses[lo:hi]), np.array([start, end]))
    cov = np.zeros((6, 6))
    for k in range(lo + 1, hi):
        t0, t1 = h.stamps[k - 1], h.stamps[k]
        cov += max(0.0, min(t1, end) - max(t0, start)) / max(t1 - t0, 1e-9) * h.covariances[k]
    return lie.inverse(a[None])[0] @ b, cov


def test_the_sources_increments_batched_are_each_sources_own(
    stream: list[Message], truth: RobotTruth
) -> None:
    t0 = truth.trajectory.stamps[0]
    # 15 s: short enough that the fusion has forgotten none of its history yet.
    fusion = run([m for m in stream if m.stamp < t0 + 15.0]).fusion
    rng = np.random.default_rng(SEED)
    for start in rng.uniform(t0 + 1.0, t0 + 14.0, 100):
        failures: dict[str, str] = {}
        got = fusion._increments(float(start), float(start) + 0.1, failures)
        assert set(got) == set(ODOMETRY_SOURCES) and not failures
        for source, (T, cov) in got.items():
            T_plain, cov_plain = _plain_increment(fusion, source, float(start), float(start) + 0.1)
            np.testing.assert_allclose(T, T_plain, rtol=0, atol=1e-12)
            np.testing.assert_allclose(cov, cov_plain, rtol=1e-14, atol=0)


def test_the_imu_is_kept_and_integrated_as_with_a_plain_queue(stream: list[Message]) -> None:
    from collections import deque

    from scipy.spatial.transform import Rotation

    fusion = OdometryFusion()
    config = fusion.config
    kept: deque[Imu] = deque()  # a plain queue, trimmed to what the fusion must keep
    checked = 0
    for m in stream[:40000]:
        if isinstance(m, Odometry):
            fusion.add_odometry(m)
        elif fusion.add_imu(m):
            kept.append(m)
        fusion.advance(m.stamp)
        while len(kept) > 2 and fusion._next_tick is not None and kept[1].stamp < fusion._next_tick - 2.0:
            kept.popleft()
        if isinstance(m, Imu) and int(m.stamp * 10) % 37 == 0:
            checked += 1
            now = m.stamp
            expected = [r.accel for r in kept if now - 1.0 <= r.stamp <= now]
            got = fusion.accelerations(now - 1.0, now)
            assert len(got) == len(expected) and all(a is b for a, b in zip(got, expected, strict=True))
            start, end = now - 0.3, now - 0.2
            readings = [r for r in kept if start - 0.05 <= r.stamp < end]
            R, still = fusion._gyro(start, end)
            if len(readings) < 2 or readings[0].stamp > start + 1e-6:
                assert R is None and not still
                continue
            plain = np.eye(3)
            for r, t1 in zip(readings, [r.stamp for r in readings[1:]] + [end], strict=True):
                span = min(t1, end) - max(r.stamp, start)
                if span > 0:
                    plain = plain @ Rotation.from_rotvec(r.gyro * span).as_matrix()
            gyro = np.array([r.gyro for r in readings])
            accel = np.array([r.accel for r in readings])
            plain_still = bool(
                np.all(np.linalg.norm(gyro, axis=1) < config.stationary_gyro_rad_s)
                and np.all(
                    np.abs(np.linalg.norm(accel, axis=1) - GRAVITY_M_S2) < config.stationary_accel_m_s2
                )
            )
            assert R is not None and still == plain_still
            np.testing.assert_allclose(R, plain, rtol=0, atol=1e-14)
    assert checked > 50
