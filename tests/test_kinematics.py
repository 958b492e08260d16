"""Kinematics: FK(IK(x)) round trips, joint limits, path IK diagnostics, time parameterisation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.config import RobotParams
from hil.geometry import make_transform
from hil.robot.kinematics import Kinematics, joint_jerk


@pytest.fixture(scope="module")
def kin() -> Kinematics:
    return Kinematics.from_params(RobotParams())


def _ceiling_configs(kin: Kinematics, n: int, seed: int) -> list[np.ndarray]:
    """Random elbow-down configurations with the tool within 30 deg of up."""
    rng = np.random.default_rng(seed)
    lo = np.radians([-150, -55, -125, -60, 15, -180])
    hi = np.radians([-30, 0, -75, 60, 80, 180])
    out = []
    while len(out) < n:
        q = rng.uniform(lo, hi)
        if kin.fk(q)[2, 2] >= math.cos(math.radians(30)):
            out.append(q)
    return out


def test_fk_ik_round_trip_from_nominal_seed(kin: Kinematics) -> None:
    for q_true in _ceiling_configs(kin, 200, seed=0):
        T = kin.fk(q_true)
        r = kin.ik(T)
        assert r.success, r
        assert kin.within_limits(r.q)
        T2 = kin.fk(r.q)
        assert np.linalg.norm(T2[:3, 3] - T[:3, 3]) <= 1e-5
        assert np.abs(T2[:3, :3] - T[:3, :3]).max() <= 1e-5


# Ceiling poses (tool0, no TCP offset) from which the solve from the nominal seed turns the base
# joint the long way round into its -185 deg limit (4 of the 10 such poses among bench/ik.py's 10,000).
BASE_LIMIT_TRAPS_DEG = [
    [-70.72, -59.14, -118.17, -19.7, 66.85, -80.05],
    [-32.09, -58.18, -105.1, 22.56, 78.78, -112.26],
    [-36.56, -55.2, -119.54, -32.32, 76.25, -94.36],
    [-79.7, -59.42, -123.35, 14.38, 65.5, -29.3],
]


def test_ik_restarts_reach_poses_where_the_base_joint_runs_into_its_limit() -> None:
    kin = Kinematics.from_params(RobotParams(tcp_offset_m=0.0))
    for q_true in np.radians(BASE_LIMIT_TRAPS_DEG):
        T = kin.fk(q_true)
        near = kin.ik(T, kin.seed, wide=False)  # restarts about the seed only
        assert not near.success and near.q[0] <= kin.lower[0] + 1e-6
        r = kin.ik(T, kin.seed)
        assert r.success and kin.within_limits(r.q)
        assert np.linalg.norm(kin.fk(r.q)[:3, 3] - T[:3, 3]) <= 1e-5


def test_tcp_offset_is_along_tool_z(kin: Kinematics) -> None:
    q = kin.seed
    T_tool = kin.fk(q, "tool0")
    T_tcp = kin.fk(q)
    assert np.allclose(T_tcp[:3, 3], T_tool[:3, 3] + kin.tcp_offset_m * T_tool[:3, 2], atol=1e-12)
    assert np.allclose(T_tcp[:3, :3], T_tool[:3, :3])


def test_joint_limits_are_respected_and_blocked_targets_reported(kin: Kinematics) -> None:
    # A pose reachable only with A2 past its +35 deg limit: the constrained solve must not cheat.
    q_bad = kin.seed.copy()
    q_bad[1] = math.radians(60.0)
    T = kin.fk(q_bad)
    r = kin.ik(T, kin.seed, restarts=3, rng=np.random.default_rng(0))
    assert kin.within_limits(r.q)
    if r.success:  # another in-limit branch may reach it; then it must be a true solution
        assert np.linalg.norm(kin.fk(r.q)[:3, 3] - T[:3, 3]) < 1e-5
    free = kin.ik(T, q_bad + 0.05, respect_limits=False)
    assert free.success and not kin.within_limits(free.q)


def test_limit_aware_step_does_not_stall_at_a_limit(kin: Kinematics) -> None:
    # Seed pinned on the A3 limit, target needing A3 just inside it: naive clipping stalls here.
    q_true = kin.seed.copy()
    q_true[2] = kin.lower[2] + math.radians(3.0)
    seed = q_true.copy()
    seed[2] = kin.lower[2]
    seed[1] += 0.2
    r = kin.ik(kin.fk(q_true), seed, restarts=0)
    assert r.success and r.iterations < 30
    assert kin.within_limits(r.q)


def test_path_ik_keeps_branch_and_flags_jumps(kin: Kinematics) -> None:
    T0 = kin.fk(kin.seed)
    n = 25
    T = np.repeat(T0[None], n, axis=0)
    T[:, 0, 3] += np.linspace(0.0, 0.2, n)
    traj = kin.ik_path(T)
    assert traj.ok and not traj.jumps
    assert np.max(np.abs(np.diff(traj.q, axis=0))) < math.radians(5)
    assert np.all(traj.q[:, 2] < 0)  # elbow-down branch all the way
    # A path that teleports 1 m mid-way must be reported as a jump, not hidden.
    T[n // 2 :, 1, 3] -= 1.0
    traj2 = kin.ik_path(T)
    assert traj2.jumps or traj2.failed


def test_wrist_singularity_is_reported(kin: Kinematics) -> None:
    q = kin.seed.copy()
    q[4] = math.radians(0.5)
    traj = kin.ik_path(np.repeat(kin.fk(q)[None], 3, axis=0), q_start=q)
    assert traj.singular == [0, 1, 2]


def test_time_parameterisation_respects_velocity_limits(kin: Kinematics) -> None:
    q = np.stack([kin.seed + np.array([0, 0, 0, 0, 0, s]) for s in np.linspace(0, 3.0, 11)])
    t = np.linspace(0.0, 0.1, 11)  # 30 rad/s on A6: far above its limit
    t_new, stretched = kin.time_parameterize(q, t, velocity_scale=0.9)
    v = np.abs(np.diff(q, axis=0)) / np.diff(t_new)[:, None]
    assert stretched == 10
    assert np.all(v <= 0.9 * kin.vmax + 1e-9)
    slow_t, none = kin.time_parameterize(q, np.linspace(0, 100, 11))
    assert none == 0 and np.allclose(slow_t, np.linspace(0, 100, 11))


def test_joint_jerk_of_a_cubic_is_its_third_derivative() -> None:
    t = np.linspace(0, 2, 201)
    q = np.stack([t**3, 0 * t], axis=1)
    j = joint_jerk(q, t, rate_hz=100.0)
    assert j["max"] == pytest.approx(6.0, rel=0.02)


def test_unknown_tool_frame_and_missing_urdf_name_the_cause(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"robot\.tool_frame"):
        Kinematics.from_params(RobotParams(tool_frame="gripper"))
    with pytest.raises(FileNotFoundError, match="URDF not found"):
        Kinematics(tmp_path / "nope.urdf", make_transform())
