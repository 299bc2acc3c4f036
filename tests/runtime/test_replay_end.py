"""A replay's end: its last on-board solve comes after the robots' last outputs (a live robot skips it)."""

from __future__ import annotations

import pickle
from pathlib import Path

from openlamp.nodes.outputs import StepOutput
from openlamp.runtime.replay import read_messages, replay_robots


def test_a_replay_without_its_last_solve_hands_out_the_same_outputs_with_one_solve_fewer(
    three_robots_50s_bag: Path,
) -> None:
    outputs: dict[bool, list[tuple[str, bytes]]] = {}
    solves: dict[bool, dict[str, int]] = {}
    for solve_at_end in (True, False):
        seen: list[tuple[str, bytes]] = []

        def listen(name: str, out: StepOutput, seen: list[tuple[str, bytes]] = seen) -> None:
            seen.append((name, pickle.dumps(out, pickle.HIGHEST_PROTOCOL)))

        nodes, _ = replay_robots(
            read_messages(three_robots_50s_bag), listener=listen, solve_at_end=solve_at_end
        )
        outputs[solve_at_end], solves[solve_at_end] = seen, {n: r.solves for n, r in nodes.items()}
    assert outputs[True] == outputs[False] and len(outputs[True]) > 100
    assert {n: s - 1 for n, s in solves[True].items()} == solves[False] and len(solves[False]) == 3
