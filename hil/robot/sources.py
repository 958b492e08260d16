"""Path sources: where a trial's object path comes from (a demonstration replay or a saved policy).

A source is a ``make_path(pickup_pose (7,), trial_seed) -> ObjectPath`` callable: the tile's path
(world frame, metres, seconds, poses ``(n, 7)`` scalar-last) picked up at ``pickup_pose`` on the
robot's stand. :func:`replay_source` replays one demonstration; :func:`policy_source` rolls a saved
:class:`hil.skills.policy.HILPolicy` out with a fresh latent sample per seed, along the
demonstrated strategy :func:`choose_strategy` finds executable at the task. A policy source also
carries ``strategy`` (that choice), ``samples`` (each seed is a new sample) and ``redraw``
(:class:`PolicyDraws`: further samples rolled out in the trial worker, only when needed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import ExecuteParams, TrajectoryParams
from hil.geometry import Array
from hil.robot.clearance import transit_clearance
from hil.robot.object_path import (
    ObjectPath,
    control_path,
    demo_path,
    offset_after_pickup,
    retarget_start,
    rollout_path,
    stand_pose,
)
from hil.robot.planning import cached_kinematics, plan_path, start_branches
from hil.robot.sim import CeilingScene
from hil.task import Task

DRAW_SEED_STEP = 7919  # draw k of a trial rolls the policy out with seed trial_seed + 7919 k
# The robot's own margin to the grid a strategy's mean path must keep (trials add their variation).
_ROBOT_MARGIN_M = 0.01
_POLICY_CACHE: dict[tuple[str, bytes], Any] = {}  # one loaded policy per process


# ---------------------------------------------------------------------------------- replays
def replay_source(ep: ExecuteParams, task: Task, demo: str) -> Any:
    """``make_path`` for a demonstration replay: ``demo`` = ``sim[:SEED]`` or a bag file.

    ``sim[:SEED]`` simulates a clean demonstration of ``task`` (:func:`simulate_demo`; SEED defaults
    to ``execute.seed``); a bag is ingested (:mod:`hil.ingest`) and its world-frame path used as
    recorded (it must already be in the world frame at ``task``). Each trial retargets the pick-up
    (:func:`retarget_start`).
    """
    if demo == "sim" or demo.startswith("sim:"):
        from hil.capture.demonstrator import simulate_demo

        seed = int(demo.split(":", 1)[1]) if ":" in demo else ep.seed
        base = demo_path(simulate_demo(task, seed))
    else:
        base = _bag_path(Path(demo))

    def make(pickup: Array, trial_seed: int) -> ObjectPath:
        held = base.held()
        return retarget_start(held, pickup)

    return make


def _bag_path(bag: Path) -> ObjectPath:
    """A bag's tile path (:func:`hil.ingest.read_bag`); it must already be in the world frame."""
    if not bag.exists():
        raise FileNotFoundError(f"--demo: no such bag {bag}")
    from hil import ingest

    df = ingest.read_bag(bag)
    frames = sorted({str(f) for f in df["frame"].unique()}) if "frame" in df.columns else []
    if frames and frames != ["world"]:
        raise ValueError(
            f"--demo {bag}: poses are in frame(s) {frames}, not 'world'; replay needs the calibrated "
            "world-frame path (use a dataset's demo or --demo sim[:SEED])"
        )
    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    return ObjectPath(
        df["t"].to_numpy(float), df[cols].to_numpy(float), df["primitive"].astype(str).to_numpy()
    )


# ---------------------------------------------------------------------------------- policies
def cached_policy(model_dir: str | Path) -> Any:
    """The :class:`HILPolicy` saved in ``model_dir``, loaded once per process (trials run in-process
    with ``execute.workers=1`` share the one :func:`policy_source` loaded). Keyed by the manifest
    too: a policy re-trained into the same directory is loaded again."""
    from hil.skills.policy import MANIFEST, HILPolicy

    key = (str(model_dir), (Path(model_dir) / MANIFEST).read_bytes())
    if key not in _POLICY_CACHE:
        _POLICY_CACHE.clear()
        _POLICY_CACHE[key] = HILPolicy.load(model_dir)
    return _POLICY_CACHE[key]


def policy_source(
    model_dir: Path, ep: ExecuteParams | None = None, tp: TrajectoryParams | None = None
) -> Any:
    """``make_for(task)`` -> ``make_path`` rolling a saved :class:`HILPolicy` out with a fresh latent
    sample per trial, along the demonstrated strategy the robot can execute at ``task``
    (:func:`choose_strategy`; ``make_path.strategy`` holds the choice and its checks). ``ep`` /
    ``tp`` default to the embedded defaults."""
    policy = cached_policy(model_dir)
    ep = ep if ep is not None else ExecuteParams()
    tp = tp if tp is not None else TrajectoryParams()

    def make_for(task: Task) -> Any:
        choice = choose_strategy(policy, task, ep, tp)
        way = int(choice["strategy"])

        def make(pickup: Array, trial_seed: int) -> ObjectPath:
            return _policy_path(policy, task, pickup, trial_seed, way, sample=True)

        make.strategy = choice  # type: ignore[attr-defined]
        make.samples = True  # type: ignore[attr-defined]  # each seed is a new latent sample (redraws)
        make.redraw = PolicyDraws(str(model_dir), way)  # type: ignore[attr-defined]  # ... rolled out in the worker
        make.policy = policy  # type: ignore[attr-defined]  # for the rollout the report shows
        return make

    return make_for


def policy_rollout(policy: Any, task: Task, pickup: Array, seed: int, strategy: int, sample: bool) -> Any:
    """The policy's :class:`hil.skills.policy.Rollout` behind a trial picked up at ``pickup (7,)``.

    The skills were learned from demonstrations picked up at the worker's stand; a start state far
    from it is outside what they know. So the rollout starts there, with this trial's pick-up
    orientation (:func:`_policy_path` then moves the pick-up to the robot's stand)."""
    from hil.capture.demonstrator import STAND_POSITION

    worker = np.asarray(pickup, dtype=float).copy()
    worker[:3] = STAND_POSITION
    return policy.rollout(task, worker, seed=seed, sample=sample, strategy=strategy)


def _policy_path(
    policy: Any, task: Task, pickup: Array, seed: int, strategy: int, sample: bool
) -> ObjectPath:
    # The rollout from the worker's stand (policy_rollout), its pick-up moved to the robot's stand
    # exactly as a replay does: the installation part of the learned path is untouched.
    learned = rollout_path(policy_rollout(policy, task, pickup, seed, strategy, sample))
    return retarget_start(learned.held(), pickup)


@dataclass(frozen=True)
class PolicyDraws:
    """Draw ``k`` of a policy trial, rolled out by the worker that runs the trial (plain data: it
    crosses process boundaries; each worker loads the policy once). Why: the rollouts then run in
    parallel with the trials' other work, not one after another in the parent process; and most
    trials execute their first sample, so a further one is rolled out only when it is needed."""

    model_dir: str
    strategy: int

    def path(
        self,
        task: Task,
        pickup: Array,
        trial_seed: int,
        k: int,
        calib: Array,
        ep: ExecuteParams,
        tp: TrajectoryParams,
    ) -> ObjectPath:
        """The control path of draw ``k`` (the same as :func:`draw_path` of the source's
        ``make_path`` gives in any process)."""
        from hil.threads import single_threaded

        policy = cached_policy(self.model_dir)

        def make(pick: Array, seed: int) -> ObjectPath:
            return _policy_path(policy, task, pick, seed, self.strategy, sample=True)

        with single_threaded():  # two trial workers on two cores: no torch thread pools on top
            return draw_path(make, pickup, trial_seed, k, calib, ep, tp)


def draw_path(
    make_path: Any,
    pickup: Array,
    trial_seed: int,
    k: int,
    calib: Array,
    ep: ExecuteParams,
    tp: TrajectoryParams,
) -> ObjectPath:
    """Draw ``k`` of a trial as the controller follows it: ``make_path``'s tile path for seed
    ``trial_seed + 7919 k``, with the trial's calibration offset ``calib (3,)`` m after the pick-up."""
    path = make_path(pickup, trial_seed + DRAW_SEED_STEP * k)
    return control_path(offset_after_pickup(path.held(), calib), ep, tp)


def choose_strategy(policy: Any, task: Task, ep: ExecuteParams, tp: TrajectoryParams) -> dict[str, Any]:
    """Pick the demonstrated strategy to execute at ``task``, and the IK branch its trials start on.

    A strategy passes when its mean rollout (from the nominal pick-up) the robot can plan (IK on one
    branch, within the limits), its tile clears the grid in transit and its links stay 1 cm from the
    grid and the pick-up stand (kinematic checks). First every strategy is checked on the branch
    nearest the nominal seed. Of those that pass, the one whose sampled trials the robot's checks
    accept most often on their first sample (``execute.strategy_samples`` of them,
    :func:`_first_accepted`; ties to the more demonstrated, and one accepting all of them ends the
    search); with ``strategy_samples`` 0 (or one strategy), the most demonstrated that passes. When
    none passes there, the same search runs over the start's other IK branches
    (:func:`hil.robot.planning.start_branches`: elbow up, the wrist flipped), strategy by strategy;
    near the pick-up stand the nominal branch can bring the forearm into it where another does not.
    If nothing passes, the nominal-branch strategy with the largest smallest margin.

    Returns ``{strategy, strategies (demos per strategy), q_start, branch, checks: [{strategy,
    branch, plan, clearance_m, robot_clearance_m, q_start[, samples_accepted]}]}`` (``q_start``: the
    chosen plan's start joints, from which every trial's IK starts; ``branch`` 0 is the nominal one,
    k the k-th other branch of the start pose).
    """
    counts = policy.strategies
    checks: list[dict[str, Any]] = []
    pickup = stand_pose(ep, task)
    kin = cached_kinematics(ep.robot)
    paths: dict[int, ObjectPath] = {}

    def check(way: int, branch: int, q0: Array | None) -> dict[str, Any] | None:
        """The check of strategy ``way`` planned from ``q0`` (None: the nominal branch); None when
        it does not pass."""
        if way not in paths:
            paths[way] = control_path(_policy_path(policy, task, pickup, ep.seed, way, sample=False), ep, tp)
        path = paths[way]
        plan = plan_path(kin, path, ep, np.random.default_rng(ep.seed), q0)
        clearance = transit_clearance(path, task, ep.robot, scene=scene)
        robot_clear = math.nan
        if plan.reason is None:
            robot_clear = scene.arm_clearance(plan.q[:: max(1, len(plan.q) // 400)])[0]
        c: dict[str, Any] = {
            "strategy": way,
            "branch": branch,
            "plan": plan.reason or "ok",
            "clearance_m": clearance,
            "robot_clearance_m": robot_clear,
            # The start joints of this plan: trials of this strategy (a few mm and a latent
            # sample away) start their IK from them, on the same branch and wrist turn.
            "q_start": plan.q[0].tolist() if plan.reason is None else None,
        }
        checks.append(c)
        ok = plan.reason is None and clearance >= 0.0 and robot_clear >= _ROBOT_MARGIN_M
        return c if ok else None

    def search(candidates: Any) -> dict[str, Any] | None:
        best: dict[str, Any] | None = None
        for way, branch, q0 in candidates:
            c = check(way, branch, q0)
            if c is None:
                continue
            if ep.strategy_samples == 0 or len(counts) == 1:
                return c
            c["samples_accepted"] = _first_accepted(policy, task, ep, tp, way, c["q_start"])
            if best is None or c["samples_accepted"] > best["samples_accepted"]:
                best = c
            if c["samples_accepted"] == ep.strategy_samples:
                break
        return best

    def other_branches() -> Any:
        for way in range(len(counts)):
            known = next((c["q_start"] for c in checks if c["strategy"] == way and c["q_start"]), None)
            for k, q0 in enumerate(start_branches(kin, paths[way], ep, known), 1):
                yield way, k, q0

    with CeilingScene(task, ep.robot, pickup) as scene:
        best = search((way, 0, None) for way in range(len(counts)))
        nominal = list(checks)
        if best is None:
            best = search(other_branches())
    if best is None:
        best = max(nominal, key=_strategy_margin)
    return {
        "strategy": best["strategy"],
        "strategies": counts,
        "checks": checks,
        "q_start": best["q_start"],
        "branch": best["branch"],
    }


STRATEGY_SEED = 104_729  # added to execute.seed: the choice's sampled trials are no trial's or forecast's


def _first_accepted(
    policy: Any, task: Task, ep: ExecuteParams, tp: TrajectoryParams, way: int, q_start: list[float] | None
) -> int:
    """Of ``execute.strategy_samples`` sampled trials of strategy ``way`` (each with its own pick-up
    offset and latent sample, as a trial's, from seeds of their own), how many the robot's checks
    before it moves accept on their first sample (:func:`hil.robot.trials.check_draw`)."""
    from hil.robot.trials import check_draw, trial_specs

    def make(pickup: Array, trial_seed: int) -> ObjectPath:
        return _policy_path(policy, task, pickup, trial_seed, way, sample=True)

    make.samples = True  # type: ignore[attr-defined]
    make.strategy = {"q_start": q_start}  # type: ignore[attr-defined]
    one = ep.model_copy(update={"draws": 1})
    accepted = 0
    for spec in trial_specs(one, tp, task, make, ep.strategy_samples, ep.seed + STRATEGY_SEED):
        with CeilingScene(task, ep.robot, spec.pickup_pose) as scene:
            accepted += check_draw(spec, task, scene, 0)[3] is None
    return accepted


def _strategy_margin(check: dict[str, Any]) -> tuple[bool, float, int]:
    """Sort key of a strategy check: plannable first, then the smallest of its tile clearance and its
    links' margin over ``_ROBOT_MARGIN_M`` (m), then the more demonstrated (lower index)."""
    robot = check["robot_clearance_m"] if check["plan"] == "ok" else -1.0
    return (check["plan"] == "ok", min(check["clearance_m"], robot - _ROBOT_MARGIN_M), -check["strategy"])
