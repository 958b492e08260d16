"""The GRU sequencer on the simulated demonstrator's own sequences: optional ``adjust`` (caused by the
levelled tile being visibly off the cell centre), ``release`` and multi-tile tasks, where the same
observation (the tile resting in its cell after ``release``) means "next tile" or "end"."""

from __future__ import annotations

import numpy as np
import pytest

from hil.capture.demonstrator import Demonstration, simulate_demo
from hil.components import GRUConfig
from hil.geometry import transform_poses
from hil.skills.policy import observation
from hil.skills.sequential import END, HMMSequencer, SequentialSkill
from hil.task import Task

LOC = (2.95, 1.5, 2.0)
FAST = 0.25  # time_scale: fewer samples, same geometry and choices


def demo_rows(d: Demonstration) -> tuple[list[str], np.ndarray]:
    """The demo's primitive names and its observation rows ``(len + 1, 2)``: row 0 at the start,
    row k + 1 at the end of primitive k (the next one's first sample, or the closing sample), in the
    frame of the cell primitive k worked on (as the assembled dataset's segments are)."""
    task = d.task
    names = [n for _, n in d.primitives]
    ends = [int(np.searchsorted(d.t, t)) for t, _ in d.primitives[1:]] + [len(d.t) - 1]
    rows = [observation(task.n_cells, transform_poses(task.T_cell_world(0), d.pose_world[:1])[0])]
    for k in ends:
        c = int(d.cell[k - 1])
        rows.append(
            observation(task.n_cells, transform_poses(task.T_cell_world(c), d.pose_world[k : k + 1])[0])
        )
    return names, np.stack(rows)


@pytest.fixture(scope="module")
def demos() -> list[tuple[list[str], np.ndarray]]:
    return [
        demo_rows(simulate_demo(Task(LOC, "2x2", n_cells=1 + k % 3), 500 + k, time_scale=FAST))
        for k in range(24)
    ]


def test_gru_predicts_held_out_demonstrator_sequences_perfectly(
    demos: list[tuple[list[str], np.ndarray]],
) -> None:
    train, test = demos[:16], demos[16:]
    seqs = [s for s, _ in train]
    te_s, te_f = [s for s, _ in test], [f for _, f in test]
    # The held-out set exercises every choice: adjust and none after `level`, next tile and end after
    # `release`, one to three cells.
    after_level = {s[k + 1] for s in te_s for k, p in enumerate(s) if p == "level"}
    assert after_level == {"adjust", "lower"}
    assert {len({*s} & {"release"}) for s in te_s} == {1}
    assert {s.count("approach") for s in te_s} == {1, 2, 3}
    assert any(s.count("adjust") for s in seqs)
    gru = SequentialSkill.fit(seqs, [f for _, f in train], GRUConfig(epochs=1000, hidden=32), seed=0)
    hmm = HMMSequencer.fit(seqs, seed=0)
    acc, hacc = gru.accuracy(te_s, te_f), hmm.accuracy(te_s)
    assert acc == 1.0
    assert hacc < acc  # tokens alone cannot tell whether a levelled tile needs an adjust
    # Step by step as a rollout asks it: the same predictions from the history and observations so far.
    for s, f in zip(te_s, te_f, strict=True):
        assert [gru.predict_next(s[:k], f[: k + 1]) for k in range(len(s) + 1)] == [*s, END]


def test_adjust_follows_level_exactly_when_the_observed_offset_is_large(
    demos: list[tuple[list[str], np.ndarray]],
) -> None:
    # The cause is in the observation the sequencer gets: log10 offset at the end of `level`.
    seen = {"adjust": [], "lower": []}
    for s, f in demos:
        for k, p in enumerate(s):
            if p == "level":
                seen[s[k + 1]].append(float(f[k + 1, 1]))
    assert seen["adjust"] and seen["lower"]
    assert min(seen["adjust"]) > np.log10(0.01)  # misplaced by at least 1 cm
    assert max(seen["lower"]) < np.log10(0.0025)  # within the slack between the webs
