"""Demonstrated strategies: grouping demos, conditioning a skill on the group, rolling one out."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from hil.components import CodecConfig, VAEConfig
from hil.skills import ReactiveSkill
from hil.skills.strategies import find_strategies, one_hot, pairwise_rms


def _demo(rng: np.random.Generator, corner: tuple[float, float], n: int = 16) -> dict[str, np.ndarray]:
    """A 'tilt' and an 'insert' segment going from ``corner`` towards the opposite one, with cm noise."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    c = np.array([*corner, -0.2])
    a = c + rng.normal(0.0, 0.01, 3)
    b = -0.5 * c + rng.normal(0.0, 0.01, 3)
    return {"tilt": np.repeat(a[None], n, axis=0), "insert": a + s * (b - a), "lift": rng.normal(size=(n, 3))}


def test_demos_of_the_same_way_group_together_and_labels_follow_group_size() -> None:
    rng = np.random.default_rng(0)
    corners = [(0.3, 0.3), (0.3, 0.3), (0.3, 0.3), (-0.3, 0.3), (-0.3, 0.3), (0.3, -0.3)]
    segs = {f"d{i}": _demo(rng, c) for i, c in enumerate(corners)}
    labels = find_strategies(segs, ("tilt", "insert"), threshold_m=0.15)
    assert [labels[f"d{i}"] for i in range(6)] == [0, 0, 0, 1, 1, 2]
    # 'lift' is noise of a metre: comparing it would split every demo into its own group.
    assert len(set(find_strategies(segs, ("lift",), threshold_m=0.15).values())) == 6
    assert set(find_strategies(segs, ("tilt", "insert"), threshold_m=0.0).values()) == {0}
    # A primitive some demo lacks is not compared; with none left every demo is one strategy.
    del segs["d5"]["tilt"], segs["d5"]["insert"]
    assert set(find_strategies(segs, ("tilt", "insert"), threshold_m=0.15).values()) == {0}


def test_complete_linkage_does_not_chain_two_ways_through_intermediate_demos() -> None:
    # Ten demos spaced 5 cm apart along a line: any two neighbours are close, the ends 45 cm apart.
    n = 8
    segs = {f"d{i}": {"tilt": np.tile([0.05 * i, 0.0, 0.0], (n, 1))} for i in range(10)}
    labels = find_strategies(segs, ("tilt",), threshold_m=0.15)
    assert len(set(labels.values())) >= 3
    d = pairwise_rms(np.stack([segs[k]["tilt"] for k in segs]))
    for a in segs:
        for b in segs:
            if labels[a] == labels[b]:
                assert d[int(a[1:]), int(b[1:])] <= 0.15 + 1e-12


def test_one_hot_columns_and_bad_labels() -> None:
    assert one_hot(0, 1).shape == (0,)
    assert one_hot(2, 3).tolist() == [0.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="strategy 3"):
        one_hot(3, 3)


def test_skill_conditioned_on_the_strategy_generates_that_way_not_the_average() -> None:
    """Two ways, 2 and 1 demos: with the one-hot as free (unshrunk) context columns each one-hot
    generates its own way; the average of the two would be 0.4 m from both."""
    rng = np.random.default_rng(1)
    n_steps = 16
    s = np.linspace(0.0, 1.0, n_steps)[:, None]
    ends = {0: np.array([0.3, 0.3, 0.1]), 1: np.array([-0.3, -0.3, 0.1])}
    trajs, ctx = [], []
    for way in (0, 0, 1):
        start = rng.normal(0.0, 0.02, 3)
        end = ends[way] + rng.normal(0.0, 0.01, 3)
        trajs.append(start + s * (end - start))
        ctx.append(np.concatenate([start, one_hot(way, 2)]))
    trajs, ctx = np.array(trajs), np.array(ctx)
    # Also under the heaviest ridge on the other context columns: the one-hot is not shrunk with them.
    for ridge in ("auto", 1e6):
        skill = ReactiveSkill.fit(
            trajs,
            ctx,
            VAEConfig(epochs=150, ridge=ridge),
            codec=CodecConfig(start_cols=(0, 1, 2)),
            seed=0,
            free_cols=(3, 4),
        )
        for way in (0, 1):
            c = np.concatenate([np.zeros(3), one_hot(way, 2)])
            end = skill.generate(c)[-1]
            assert np.linalg.norm(end - ends[way]) < 0.05, (ridge, way, end)


class _TwoWays:
    """A policy with two demonstrated strategies (3 and 2 demos): strategy 1 rolls out the clean
    simulated demonstration, strategy 0 the same moved ``offset`` after the pick-up (0: the same)."""

    def __init__(self, offset: tuple[float, float, float]) -> None:
        from hil.capture.demonstrator import simulate_demo
        from hil.robot.object_path import demo_path
        from hil.task import ORIGINAL_LOCATION, Task

        self.base = demo_path(simulate_demo(Task(location=ORIGINAL_LOCATION), 1))
        self.offset = np.asarray(offset, dtype=float)
        self.asked: list[tuple[int, bool]] = []

    @property
    def strategies(self) -> list[int]:
        return [3, 2]

    def rollout(
        self, task: object, start: object, seed: int | None = None, sample: bool = False, strategy: int = 0
    ):
        from hil.robot.object_path import offset_after_pickup
        from hil.skills.policy import Rollout

        self.asked.append((strategy, sample))
        p = self.base if strategy == 1 else offset_after_pickup(self.base, self.offset)
        n = len(p.t)
        return Rollout(p.t, p.pose_world, p.pose_world, p.primitive, np.zeros(n, dtype=np.int64))


@pytest.fixture
def execution() -> tuple[Any, Any, Any]:
    from hil.config import load_params
    from hil.task import ORIGINAL_LOCATION, Task

    params = load_params(None, ["runtime.workers=1"])
    return Task(location=ORIGINAL_LOCATION), params.execute, params.trajectory


def test_the_robot_executes_the_strategy_it_can_not_the_most_demonstrated(
    execution: tuple[Any, Any, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    from hil.robot import sources
    from hil.robot.sources import choose_strategy

    task, ep, tp = execution
    # The simulated demonstration passes the link check at this margin (its links come 7.9 mm from the stand).
    monkeypatch.setattr(sources, "_ROBOT_MARGIN_M", 0.005)
    # Strategy 0, the most demonstrated, aims 30 cm off the cell: its tile hits the grid in transit.
    off = _TwoWays((0.3, 0.0, 0.0))
    got = choose_strategy(off, task, ep.model_copy(update={"strategy_samples": 0}), tp)
    assert got["strategy"] == 1 and got["strategies"] == [3, 2]
    first, second = got["checks"]
    assert first["plan"] == "ok" and first["clearance_m"] < -0.1  # planned, but through the T-bars
    assert second["clearance_m"] > 0 and second["robot_clearance_m"] >= 0.005
    assert got["q_start"] == second["q_start"] is not None
    # Both executable: the more demonstrated, and the search stops there.
    same = choose_strategy(_TwoWays((0.0, 0.0, 0.0)), task, ep.model_copy(update={"strategy_samples": 0}), tp)
    assert same["strategy"] == 0 and len(same["checks"]) == 1
    # With sampled trials scored, the strategy whose first samples the checks accept wins; one that
    # accepts all of them ends the search.
    scored = _TwoWays((0.0, 0.0, 0.0))
    best = choose_strategy(scored, task, ep.model_copy(update={"strategy_samples": 2}), tp)
    assert best["strategy"] == 0 and best["checks"][0]["samples_accepted"] == 2 and len(best["checks"]) == 1
    assert (0, True) in scored.asked  # the samples were drawn from the policy


def test_with_no_executable_strategy_the_one_with_the_largest_margin_is_chosen(
    execution: tuple[Any, Any, Any],
) -> None:
    from hil.robot.sources import choose_strategy

    task, ep, tp = execution
    # At the default 1 cm link margin neither passes; strategy 1 misses it by 2 mm, strategy 0 hits the grid.
    got = choose_strategy(_TwoWays((0.3, 0.0, 0.0)), task, ep, tp)
    nominal = [c for c in got["checks"] if c["branch"] == 0]
    assert got["strategy"] == 1 and got["branch"] == 0 and len(nominal) == 2
    assert all("samples_accepted" not in c for c in got["checks"])


class _OneWay(_TwoWays):
    """A policy with one demonstrated strategy: the clean simulated demonstration of ``task``."""

    def __init__(self, task: Any) -> None:
        from hil.capture.demonstrator import simulate_demo
        from hil.robot.object_path import demo_path

        self.base = demo_path(simulate_demo(task, 1))
        self.offset = np.zeros(3)
        self.asked = []

    @property
    def strategies(self) -> list[int]:
        return [5]


def test_where_the_nominal_elbow_takes_the_arm_into_the_stand_the_trials_run_on_another_branch(
    execution: tuple[Any, Any, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    from hil.robot import sources
    from hil.robot.sources import choose_strategy
    from hil.robot.trials import run_trial, trial_specs
    from hil.task import Task

    _, ep, tp = execution
    monkeypatch.setattr(sources, "_ROBOT_MARGIN_M", 0.005)
    # A cell near the pick-up stand: on the branch nearest the nominal seed (elbow down) the
    # forearm passes 75 mm into the stand as the tile leaves it.
    task = Task(location=(2.65, 1.2, 2.2), tile="2x2")
    policy = _OneWay(task)
    got = choose_strategy(policy, task, ep.model_copy(update={"strategy_samples": 0}), tp)
    nominal = got["checks"][0]
    assert nominal["branch"] == 0 and nominal["plan"] == "ok" and nominal["robot_clearance_m"] < -0.05
    chosen = next(c for c in got["checks"] if c["branch"] == got["branch"])
    assert got["branch"] >= 1 and chosen["robot_clearance_m"] >= 0.005
    assert got["q_start"] == chosen["q_start"]
    assert np.sign(got["q_start"][2]) != np.sign(nominal["q_start"][2])  # the other elbow (A3)

    # A trial of that strategy starts its IK there, stays on the branch and places the tile.
    def make(pickup: Any, seed: int) -> Any:
        return sources._policy_path(policy, task, pickup, seed, 0, sample=True)

    make.strategy = got  # type: ignore[attr-defined]
    spec = trial_specs(ep.model_copy(update={"draws": 1}), tp, task, make, 1, ep.seed)[0]
    rec = run_trial(spec)
    assert rec.success, (rec.reason, rec.detail)
    assert np.sign(rec.motion["q"][0][2]) == np.sign(got["q_start"][2])
    # Without the start, the same trial runs on the nominal elbow into the stand.
    make.strategy = {}  # type: ignore[attr-defined]
    spec = trial_specs(ep.model_copy(update={"draws": 1}), tp, task, make, 1, ep.seed)[0]
    assert run_trial(spec).reason == "robot_collision"
