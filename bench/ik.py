"""IK benchmark: our Pinocchio DLS vs pybullet calculateInverseKinematics on 10,000 ceiling poses.

Poses: FK of random elbow-down KR120 configurations in the ceiling workspace (tool0 z within 35 deg
of up, tool0 height 1.5-2.6 m). Both solvers start from the nominal elbow-down seed (not the answer)
and must reach 1e-5 m and 1e-5 rad on tool0 (TCP offset 0, so both solve the same frame). pybullet
is run to the same tolerance by repeated calls (joints reset to each result, at most 60 calls).
Prints a table and writes bench/results/ik.json.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil import paths  # noqa: E402
from hil.config import RobotParams  # noqa: E402
from hil.geometry import matrix_to_quat, quat_angle  # noqa: E402
from hil.robot.kinematics import Kinematics  # noqa: E402

N = 10_000
TOL = 1e-5


def targets(kin: Kinematics, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    lo = np.radians([-150, -60, -125, -60, 10, -180])
    hi = np.radians([-30, 0, -70, 60, 80, 180])
    out: list[np.ndarray] = []
    while len(out) < n:
        q = rng.uniform(lo, hi)
        T = kin.fk(q)
        if T[2, 2] >= math.cos(math.radians(35)) and 1.5 <= T[2, 3] <= 2.6:
            out.append(T)
    return out


def bench_ours(kin: Kinematics, Ts: list[np.ndarray]) -> dict[str, float]:
    times, ok = [], 0
    for T in Ts:
        t0 = time.perf_counter()
        r = kin.ik(T, kin.seed, tol=TOL)
        times.append(time.perf_counter() - t0)
        if r.success:
            T2 = kin.fk(r.q)
            ok += bool(np.linalg.norm(T2[:3, 3] - T[:3, 3]) <= TOL and kin.within_limits(r.q))
    return _stats(times, ok, len(Ts))


def bench_pybullet(kin: Kinematics, Ts: list[np.ndarray], robot: RobotParams) -> dict[str, float]:
    import pybullet as p

    from hil.robot.sim import _quiet_stdout

    c = p.connect(p.DIRECT)
    with _quiet_stdout():
        rid = p.loadURDF(
            str(paths.kr120_urdf()), basePosition=list(robot.base), useFixedBase=True, physicsClientId=c
        )
    names = {
        p.getJointInfo(rid, i, physicsClientId=c)[12].decode(): i
        for i in range(p.getNumJoints(rid, physicsClientId=c))
    }
    tool = names["tool0"]
    arm = [
        i
        for i in range(p.getNumJoints(rid, physicsClientId=c))
        if p.getJointInfo(rid, i, physicsClientId=c)[2] == p.JOINT_REVOLUTE
    ]
    times, ok, calls = [], 0, []
    for T in Ts:
        pos, orn = T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist()
        t0 = time.perf_counter()
        for j, v in zip(arm, kin.seed, strict=True):
            p.resetJointState(rid, j, float(v), physicsClientId=c)
        success, n_calls = False, 0
        for _ in range(60):
            n_calls += 1
            q = p.calculateInverseKinematics(rid, tool, pos, orn, physicsClientId=c)
            for j, v in zip(arm, q, strict=True):
                p.resetJointState(rid, j, v, physicsClientId=c)
            st = p.getLinkState(rid, tool, computeForwardKinematics=True, physicsClientId=c)
            if np.linalg.norm(np.subtract(st[4], pos)) <= TOL and float(quat_angle(st[5], orn)) <= TOL:
                success = True
                break
        times.append(time.perf_counter() - t0)
        calls.append(n_calls)
        ok += bool(success and kin.within_limits(np.asarray(q)))
    p.disconnect(physicsClientId=c)
    out = _stats(times, ok, len(Ts))
    out["median_calls"] = float(np.median(calls))
    return out


def _stats(times: list[float], ok: int, n: int) -> dict[str, float]:
    t = np.asarray(times) * 1e3
    return {
        "success_rate": ok / n,
        "median_ms": float(np.median(t)),
        "p99_ms": float(np.percentile(t, 99)),
        "mean_ms": float(t.mean()),
    }


def main() -> None:
    robot = RobotParams(tcp_offset_m=0.0)
    kin = Kinematics.from_params(robot)
    Ts = targets(kin, N, np.random.default_rng(2026))
    ours = bench_ours(kin, Ts)
    pb = bench_pybullet(kin, Ts, robot)
    ratio = pb["median_ms"] / ours["median_ms"]
    print(
        f"IK benchmark: {N} random reachable KR120 ceiling poses, tolerance {TOL:g} m / {TOL:g} rad, seed = nominal"
    )
    print(f"{'solver':<34}{'success':>10}{'median ms':>11}{'p99 ms':>9}{'mean ms':>9}")
    for name, r in (("pinocchio DLS (hil)", ours), ("pybullet IK, repeated calls", pb)):
        print(
            f"{name:<34}{100 * r['success_rate']:>9.2f}%{r['median_ms']:>11.3f}{r['p99_ms']:>9.3f}{r['mean_ms']:>9.3f}"
        )
    print(
        f"pybullet median calls per solve: {pb['median_calls']:.0f}; median time ratio pybullet/ours: {ratio:.2f}x"
    )
    print(
        f"target: 100 % success and median <= 0.15 ms -> {'met' if ours['success_rate'] == 1.0 and ours['median_ms'] <= 0.15 else 'NOT met'}"
    )
    out = ROOT / "bench" / "results" / "ik.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps({"n": N, "tolerance": TOL, "ours": ours, "pybullet": pb, "ratio_median": ratio}, indent=2)
    )


if __name__ == "__main__":
    main()
