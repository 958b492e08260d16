"""P(success) of a task before anything moves: the model's samples through the robot's own checks.

A trial tries up to ``execute.draws`` latent samples in order and executes the first one that passes
what the robot checks before it moves (the tile's path ends at the cell and clears the grid, and the
arm can plan it, :func:`check_draw`), or the last one when none does. The forecast runs
``execute.forecast_samples`` trials as far as those checks go, nothing simulated: each with its own
pick-up offset and latent samples, drawn as a trial's are but from a seed of its own (no trial's
draw is reused). The sample a trial would execute is then judged by what is known before moving
(:func:`draws_accepted`): it has a plan, its path ends at the cell, and the arm's links keep off the
grid and the pick-up stand along the plan. A tile path that grazes a T-bar (deeper than
``execute.graze_tolerance_m``, on a trial's last sample) is not counted against it: the trials place
such tiles (``bench/forecast_proxies.py`` measures each of
these proxies against the physics, on cells the coverage map does not use). Of ``n`` such trials,
``k`` would succeed (``first`` on their first sample). With a uniform prior on the share,
``p_success = (k + 1) / (n + 2)`` and ``p_first = (first + 1) / (n + 2)`` (posterior means: 8 of 8
is 0.9, 0 of 8 is 0.1, never a certainty from eight observations). The physics of the placement
itself is not in it; the coverage map (``bench/coverage.py``) measures how well it predicts the
observed success (Brier score).

Before that, a reach check that asks nothing of the model (:func:`reach_check`): the arm must
reach the cell's target placement (IK of the TCP that holds the tile there, from any seed) with its
links off the grid and the pick-up stand (a cell right above the stand puts the wrist into it), and
it must be able to plan a clean demonstration of the task (the simulated demonstrator's motion for this
cell, replayed): the placement alone can be in reach where the tilted pass through the opening is
not. A cell that fails either is reported as out of reach (``reachable: false``), not as failed
trials.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from hil.config import ExecuteParams, TrajectoryParams
from hil.robot.trials import Outlook, draws_accepted, trial_specs
from hil.task import Task

FORECAST_SEED = 7_919  # added to execute.seed: the forecast's draws are not the trials'


@dataclass(frozen=True)
class Forecast:
    """What the robot expects of a task before it moves (JSON: :meth:`to_json`)."""

    reachable: bool
    detail: str  # why not, when out of reach
    samples: int  # trials put through the checks (0 when out of reach)
    accepted: int  # of those, how many would succeed (Outlook.succeeds) within execute.draws
    draws: int  # samples a trial may try (execute.draws)
    first: int = 0  # of those, how many on their first sample
    failures: dict[str, int] = field(default_factory=dict)  # the others: why not (Outlook.why), counted

    @property
    def p_first(self) -> float:
        """P(a trial's first sample is accepted and succeeds): posterior mean under a uniform prior."""
        return (self.first + 1) / (self.samples + 2) if self.reachable else 0.0

    @property
    def p_success(self) -> float:
        """P(a trial succeeds, redraws included), as :attr:`p_first`; 0 out of reach."""
        return (self.accepted + 1) / (self.samples + 2) if self.reachable else 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "reachable": self.reachable,
            "detail": self.detail,
            "samples": self.samples,
            "accepted": self.accepted,
            "first": self.first,
            "draws": self.draws,
            "p_first": self.p_first,
            "p_success": self.p_success,
            "failures": dict(self.failures),
        }

    def why_not(self) -> str:
        """The checks' reasons against the trials that would not succeed, most common first
        (``"arm into the pick-up stand: 8"``); empty when every trial would."""
        return ", ".join(f"{k}: {v}" for k, v in sorted(self.failures.items(), key=lambda kv: -kv[1]))


def reach_check(
    ep: ExecuteParams, tp: TrajectoryParams, task: Task, placement_only: bool = False
) -> tuple[bool, str]:
    """Whether the arm reaches the cell: its target placement (the TCP holding the tile at
    :meth:`Task.target_pose`, any joint branch within the limits, with the arm's links off the grid
    and the pick-up stand) and, unless ``placement_only``, a clean demonstration of the task,
    replayed, passes the robot's checks (its arm's path aside). Returns ``(reachable, why not)``."""
    from hil.robot.kinematics import tcp_path_from_tile
    from hil.robot.planning import cached_kinematics
    from hil.robot.sim import CeilingScene
    from hil.robot.sources import replay_source
    from hil.robot.trials import check_draw

    kin = cached_kinematics(ep.robot)
    where = ", ".join(f"{v:.2f}" for v in task.location)
    T = tcp_path_from_tile(task.target_pose()[None])[0]
    r = kin.ik_global(T, tol=ep.robot.ik_tolerance_m)
    if not r.success:
        short = f"{1000 * r.pos_err:.0f} mm short"
        return False, f"no arm configuration puts the tile at the cell ({where}) m: {short}"
    hit = _placement_hit(kin, ep, task, T, r.q)
    if hit:
        return False, f"with the tile in the cell ({where}) m {hit}"
    if placement_only:
        return True, ""
    clean = ep.model_copy(update={"pickup_noise_m": 0.0, "calibration_noise_m": 0.0})
    spec = trial_specs(clean, tp, task, replay_source(clean, task, "sim"), 1, ep.seed + FORECAST_SEED)[0]
    with CeilingScene(task, ep.robot, spec.pickup_pose) as scene:
        # The demonstrator's own way through the opening may sweep the arm where a learned way
        # would not: only the placement is checked against the grid and the stand (above).
        why = check_draw(spec, task, scene, 0, arm=False)[3]
    if why is not None:
        return False, f"a clean demonstration of the cell ({where}) m cannot be executed: {why}"
    return True, ""


def _placement_hit(kin: Any, ep: ExecuteParams, task: Task, T: Any, q: Any, starts: int = 16) -> str:
    """Why no arm configuration that holds the tile at the cell (TCP ``T (4, 4)``; ``q`` the IK's
    own) keeps off the grid and the pick-up stand, or "" when ``q`` or one of ``starts`` others from
    random seeds does (kinematic, at the placement only)."""
    import numpy as np

    from hil.robot.object_path import stand_pose
    from hil.robot.sim import CeilingScene

    rng = np.random.default_rng(ep.seed)
    with CeilingScene(task, ep.robot, stand_pose(ep, task)) as scene:
        d, body, _, link = scene.arm_clearance(np.asarray(q)[None])
        for _ in range(starts if d < 0.0 else 0):
            r = kin.ik(
                T, rng.uniform(kin.lower, kin.upper), tol=ep.robot.ik_tolerance_m, restarts=0, max_iter=80
            )
            if r.success and scene.arm_clearance(r.q[None])[0] >= 0.0:
                return ""
    if d >= 0.0:
        return ""
    what = "the grid" if body == "grid" else "the pick-up stand (execute.stand)"
    return f"the arm's {link} is {-1000 * d:.0f} mm into {what} in every configuration tried"


def forecast(
    ep: ExecuteParams,
    tp: TrajectoryParams,
    task: Task,
    make_path: Any,
    samples: int | None = None,
    run_checks: Callable[[Sequence[Any]], list[Outlook]] | None = None,
) -> Forecast:
    """The task's :class:`Forecast` from ``samples`` (default ``execute.forecast_samples``) samples of
    ``make_path`` (as :func:`hil.robot.execute.execute_run` takes it). ``run_checks(specs)``: where the
    checks run (default: here, in order; a flow passes its task runner's). The clean demonstration of
    :func:`reach_check` is checked only when no trial's sample could be planned to the cell (it tells
    a cell out of reach from one the model fails at; a planned sample shows the cell is in reach,
    even if the arm would touch something on the way: that is a forecast failure, not out of reach)."""
    n = ep.forecast_samples if samples is None else samples
    ok, detail = reach_check(ep, tp, task, placement_only=True)
    if not ok:
        return Forecast(False, detail, 0, 0, ep.draws)
    found: list[Outlook] = []
    if n > 0:
        specs = trial_specs(ep, tp, task, make_path, n, ep.seed + FORECAST_SEED)
        found = list(run_checks(specs) if run_checks is not None else [draws_accepted(x) for x in specs])
    if not any(o.planned for o in found):
        ok, detail = reach_check(ep, tp, task)
        if not ok:
            return Forecast(False, detail, 0, 0, ep.draws)
    failures = Counter(o.why or "" for o in found if not o.succeeds)
    return Forecast(
        True,
        "",
        n,
        sum(o.succeeds for o in found),
        ep.draws,
        sum(o.first_succeeds for o in found),
        dict(failures),
    )
