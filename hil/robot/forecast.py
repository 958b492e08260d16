"""P(success) of a task before anything moves: the model's samples through the robot's own checks.

A trial succeeds when one of its up to ``execute.draws`` latent samples passes what the robot checks
before it moves (the tile's path clears the grid and the arm can plan it, :func:`check_draw`) and
then places the tile. The forecast rolls out ``execute.forecast_samples`` samples of the policy at
the task (each with its own pick-up offset, drawn as a trial's are but from a seed of its own, so
no trial's draw is reused), and counts those the checks accept: ``p_first`` is that share,
``p_success = 1 - (1 - p_first) ** draws`` the chance that a trial finds an accepted sample. What
happens after the checks (the physics of the placement) is not in it; the coverage map
(``bench/coverage.py``) measures how well it predicts the observed success (Brier score).

Before that, a reach check that asks nothing of the model (:func:`reach_check`): the arm must
reach the cell's target placement (IK of the TCP that holds the tile there, from any seed), and it
must be able to plan a clean demonstration of the task (the simulated demonstrator's motion for this
cell, replayed): the placement alone can be in reach where the tilted pass through the opening is
not. A cell that fails either is reported as out of reach (``reachable: false``), not as failed
trials.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.config import ExecuteParams, TrajectoryParams
from hil.task import Task

FORECAST_SEED = 7_919  # added to execute.seed: the forecast's draws are not the trials'
OUT_OF_REACH = "out_of_reach"


@dataclass(frozen=True)
class Forecast:
    """What the robot expects of a task before it moves (JSON: :meth:`to_json`)."""

    reachable: bool
    detail: str  # why not, when out of reach
    samples: int  # samples put through the checks (0 when out of reach)
    accepted: int
    draws: int  # samples a trial may try (execute.draws)

    @property
    def p_first(self) -> float:
        """Share of samples the checks accept: P(a trial's first sample is executed)."""
        return self.accepted / self.samples if self.samples else 0.0

    @property
    def p_success(self) -> float:
        """P(a trial finds an accepted sample within its draws); 0 out of reach."""
        return 1.0 - (1.0 - self.p_first) ** self.draws if self.reachable else 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "reachable": self.reachable,
            "detail": self.detail,
            "samples": self.samples,
            "accepted": self.accepted,
            "draws": self.draws,
            "p_first": self.p_first,
            "p_success": self.p_success,
        }


def reach_check(
    ep: ExecuteParams, tp: TrajectoryParams, task: Task, placement_only: bool = False
) -> tuple[bool, str]:
    """Whether the arm reaches the cell: its target placement (the TCP holding the tile at
    :meth:`Task.target_pose`, any joint branch within the limits) and, unless ``placement_only``, a
    clean demonstration of the task, replayed, passes the robot's checks. Returns ``(reachable, why
    not)``."""
    from hil.robot.kinematics import tcp_path_from_tile
    from hil.robot.planning import cached_kinematics
    from hil.robot.sim import CeilingScene
    from hil.robot.sources import replay_source
    from hil.robot.trials import check_draw, trial_specs

    kin = cached_kinematics(ep.robot)
    where = ", ".join(f"{v:.2f}" for v in task.location)
    T = tcp_path_from_tile(task.target_pose()[None])[0]
    r = kin.ik_global(T, tol=ep.robot.ik_tolerance_m)
    if not r.success:
        short = f"{1000 * r.pos_err:.0f} mm short"
        return False, f"no arm configuration puts the tile at the cell ({where}) m: {short}"
    if placement_only:
        return True, ""
    clean = ep.model_copy(update={"pickup_noise_m": 0.0, "calibration_noise_m": 0.0})
    spec = trial_specs(clean, tp, task, replay_source(clean, task, "sim"), 1, ep.seed + FORECAST_SEED)[0]
    with CeilingScene(task, ep.robot, spec.pickup_pose) as scene:
        why = check_draw(spec, task, scene, 0)[3]
    if why is not None:
        return False, f"a clean demonstration of the cell ({where}) m cannot be executed: {why}"
    return True, ""


def forecast(
    ep: ExecuteParams,
    tp: TrajectoryParams,
    task: Task,
    make_path: Any,
    samples: int | None = None,
    run_checks: Callable[[Sequence[Any]], list[bool]] | None = None,
) -> Forecast:
    """The task's :class:`Forecast` from ``samples`` (default ``execute.forecast_samples``) samples of
    ``make_path`` (as :func:`hil.robot.execute.execute_run` takes it). ``run_checks(specs)``: where the
    checks run (default: here, in order; a flow passes its task runner's). The clean demonstration of
    :func:`reach_check` is checked only when no sample was accepted (it tells a cell out of reach
    from one the model fails at; a sample the checks accept shows the cell is in reach)."""
    from hil.robot.trials import first_draw_accepted, trial_specs

    n = ep.forecast_samples if samples is None else samples
    ok, detail = reach_check(ep, tp, task, placement_only=True)
    if not ok:
        return Forecast(False, detail, 0, 0, ep.draws)
    accepted = 0
    if n > 0:
        specs = trial_specs(ep, tp, task, make_path, n, ep.seed + FORECAST_SEED)
        checks = run_checks if run_checks is not None else (lambda s: [first_draw_accepted(x) for x in s])
        accepted = int(np.sum(checks(specs)))
    if accepted == 0:
        ok, detail = reach_check(ep, tp, task)
        if not ok:
            return Forecast(False, detail, 0, 0, ep.draws)
    return Forecast(True, "", n, accepted, ep.draws)
