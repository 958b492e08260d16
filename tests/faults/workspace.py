"""The fault corpus's world: a small project with good outputs, real servers, and how a case runs.

:func:`build_golden` makes, once per session, a project directory holding good outputs of every
kind a fault could damage: demonstration bags (ROS1 files and a ROS2 directory), a local lake with
them pushed, a federated dataset, a trained policy (also pushed as lake knowledge), a calibration
recording and artifact. Each case runs in a fresh copy of it (:class:`Workspace`), so a case can
damage what it likes, and the runner can tell whether good outputs survived.

Cases run the real ``hil`` command in a subprocess, against a real moto S3 server and, for S3
faults a real server cannot produce, through :class:`tests.faults.proxy.FaultProxy`.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

BIN = Path(sys.executable).parent
PROJECT = Path(__file__).resolve().parents[2]

# Small but real: the policy trains in seconds, the execution stage runs 2 trials in one process.
PARAMS: dict[str, Any] = {
    "train": {
        "datasets": ["D1"],
        "epochs": 20,
        "folds": 2,
        "gru_epochs": 30,
        "hidden": 16,
        "samples": 4,
        "gmr_components": 2,
        "sequencer_pool": [],
    },
    "assemble": {"datasets": {"D1": {"sets": ["d1"]}}},
    "demos": {
        "sets": [
            {"name": "d1", "location": [2.95, 1.5, 2.0], "tile": "2x2", "count": 3, "seed": 1},
        ],
        "calibration": {"readings": 60},
    },
    "execute": {"datasets": ["D1"], "trials": 2},
    "runtime": {"workers": 1},
    "lake": {"retries": 3, "timeout_s": 5.0, "cache_dir": None},
}


def tree_hashes(root: Path, rel: str) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``root/rel`` (a file or a directory)."""
    base = root / rel
    if base.is_file():
        return {rel: hashlib.sha256(base.read_bytes()).hexdigest()}
    if not base.is_dir():
        return {}
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(base.rglob("*"))
        if p.is_file()
    }


def build_golden(root: Path) -> None:
    """Write the golden project (see the module docstring) into ``root``."""
    from hil.calibration import calibration_task, run_calibrate
    from hil.capture.bags import write_demo_bag
    from hil.capture.demonstrator import simulate_set
    from hil.capture.record import record_calibration
    from hil.config import params_from_dict
    from hil.lake import push_bag
    from hil.lake.local import LocalStore
    from hil.task import Task
    from hil.train import train_one
    from tests.test_train import small_tasks, write_dataset

    root.mkdir(parents=True, exist_ok=True)
    (root / "params.yaml").write_text(yaml.safe_dump(PARAMS, sort_keys=False))
    params = params_from_dict(PARAMS)
    task = Task((2.95, 1.5, 2.0), "2x2")
    demos = simulate_set(task, 3, 1, 0.0, params.demos.noise, params.demos.dtec)
    bags = root / "bags"
    for i, d in enumerate(demos):
        write_demo_bag(d, bags / f"demo{i}.bag", "ros1")
    write_demo_bag(
        simulate_set(task, 1, 9, 0.0, params.demos.noise, params.demos.dtec)[0], bags / "demo_ros2", "ros2"
    )
    cal_bag = record_calibration(params.demos, root / "data" / "incoming" / "calibration", "site-a")
    cell = calibration_task(params.demos.calibration, params.demos.sets, "site-a")
    run_calibrate(
        params.calibrate, [cal_bag], cell, root / "data" / "calibration" / "site-a.json", site="site-a"
    )
    lake = LocalStore(root / "data" / "lake")
    for b in sorted(bags.iterdir()):
        push_bag(lake, b)
    write_dataset(root / "data" / "datasets" / "D1", small_tasks(), seed=0, n_steps=12)
    r = train_one(params.train, "D1", root / "data" / "datasets", root / "data" / "models")
    from hil.skills.policy import HILPolicy

    HILPolicy.push(Path(r.policy_dir), lake, r.model_id)
    (root / "model_id").write_text(r.model_id)


@dataclass
class Servers:
    """The session's real servers: moto (S3), a fault proxy in front of it, a Prefect API server."""

    s3: str
    proxy: Any
    prefect_api: str


@dataclass
class Result:
    code: int
    stdout: str
    stderr: str
    seconds: float

    @property
    def text(self) -> str:
        return self.stdout + self.stderr


@dataclass
class Workspace:
    """One case's copy of the golden project, its S3 bucket (if any) and its environment."""

    root: Path
    servers: Servers
    bucket: str | None = None
    env: dict[str, str] = field(default_factory=dict)

    @property
    def model_id(self) -> str:
        return (self.root / "model_id").read_text().strip()

    @property
    def s3_url(self) -> str:
        assert self.bucket is not None, "this case has no bucket (set s3=True)"
        return f"s3://{self.bucket}/hil"

    def s3_client(self) -> Any:
        import boto3

        return boto3.client("s3", endpoint_url=self.servers.s3)

    def make_bucket(self, push: bool = True) -> None:
        """A fresh bucket on the moto server, with the golden bags pushed (directly, not by proxy)."""
        from hil.lake import push_bag
        from hil.lake.store import open_store

        self.bucket = f"fault-{uuid.uuid4().hex[:12]}"
        self.s3_client().create_bucket(Bucket=self.bucket)
        if push:
            store = open_store(self.s3_url, endpoint_url=self.servers.s3)
            for b in sorted((self.root / "bags").iterdir()):
                push_bag(store, b)

    def s3_keys(self, suffix: str = "") -> list[str]:
        """The bucket's keys ending in ``suffix``, the catalog index aside (tests/test_index.py)."""
        pages = self.s3_client().get_paginator("list_objects_v2").paginate(Bucket=self.bucket)
        return sorted(
            o["Key"]
            for page in pages
            for o in page.get("Contents", [])
            if o["Key"].endswith(suffix) and "/catalog/" not in f"/{o['Key']}"
        )

    def local_keys(self, suffix: str = "") -> list[Path]:
        """The local lake's files ending in ``suffix``, the catalog index aside."""
        lake = self.root / "data" / "lake"
        return sorted(
            p for p in lake.rglob(f"*{suffix}") if p.is_file() and p.relative_to(lake).parts[0] != "catalog"
        )

    def base_env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            {
                "PATH": f"{BIN}{os.pathsep}{env.get('PATH', '')}",
                "HIL_ROOT": str(self.root),
                "PREFECT_HOME": str(self.root / ".prefect"),
                "PREFECT_API_URL": self.servers.prefect_api,
                "MLFLOW_TRACKING_URI": f"sqlite:///{self.root / 'mlflow.db'}",
                "AWS_ENDPOINT_URL": self.servers.s3,
            }
        )
        for k in ("HIL_LAKE_URL", "HIL_DEBUG"):
            env.pop(k, None)
        return env

    def run(self, argv: list[str], env: dict[str, str] | None = None, timeout: float = 180) -> Result:
        t0 = time.monotonic()
        full = {**self.base_env(), **self.env, **(env or {})}
        full = {k: v for k, v in full.items() if v is not None}
        proc = subprocess.run(
            [str(BIN / "hil"), *argv],
            cwd=self.root,
            env=full,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
        return Result(proc.returncode, proc.stdout, proc.stderr, time.monotonic() - t0)

    def start(self, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen[str]:
        full = {**self.base_env(), **self.env, **(env or {})}
        full = {k: v for k, v in full.items() if v is not None}
        return subprocess.Popen(
            [str(BIN / "hil"), *argv],
            cwd=self.root,
            env=full,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )


def copy_golden(golden: Path, dest: Path) -> Path:
    shutil.copytree(golden, dest, symlinks=True)
    return dest
