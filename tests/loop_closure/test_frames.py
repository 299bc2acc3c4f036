"""Which robots' estimates share a frame: a gate's world frame, or one an accepted closure gave them."""

from __future__ import annotations

from openlamp.loop_closure.frames import FrameGroups


def test_robots_a_gate_put_in_the_world_share_its_frame_and_others_do_not() -> None:
    frames = FrameGroups(anchored=["a", "b"], links=[])
    assert frames.same("a", "b") and frames.same("b", "a")
    assert not frames.same("a", "c") and not frames.same("c", "d")
    assert frames.same("c", "c")  # a robot's own nodes are always in its frame


def test_a_closure_ties_two_frames_and_through_them_the_world() -> None:
    frames = FrameGroups(anchored=["a"], links=[("c", "d"), ("d", "a")])
    assert frames.same("c", "a") and frames.same("c", "d")  # c reaches the world through d
    assert not frames.same("c", "e")
    unanchored = FrameGroups(anchored=[], links=[("c", "d")])
    assert unanchored.same("d", "c") and not unanchored.same("c", "a")


def test_a_shared_start_takes_every_robot_in_one_frame() -> None:
    assert FrameGroups(anchored=[], links=[], shared=True).same("a", "z")
