"""Helpers shared by the benchmarks: a loopback moto S3 server, synthetic demo bags."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

T0_NS = 1_700_000_000_000_000_000


def local_s3_environment() -> None:
    """Dummy credentials for the loopback server, and never a cloud metadata probe."""
    import os

    for k, v in {
        "AWS_EC2_METADATA_DISABLED": "true",
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
    }.items():
        os.environ[k] = v


def start_moto() -> tuple[subprocess.Popen[bytes], str]:
    """Start ``moto_server`` on a free port; returns the process and its URL once it answers."""
    exe = shutil.which("moto_server") or str(Path(sys.executable).with_name("moto_server"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    proc = subprocess.Popen(
        [exe, "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url, timeout=1)  # loopback only
            return proc, url
        except Exception:
            time.sleep(0.1)
    proc.terminate()
    raise RuntimeError(f"moto_server at {url} did not answer within 20 s")


def write_bag(
    path: Path,
    target_bytes: int,
    seed: int,
    task: dict[str, Any] | None = None,
    origin: tuple[float, float, float] = (2.95, 1.5, 2.0),
    t0: int = T0_NS,
) -> Path:
    """A ROS1 demo bag of about ``target_bytes``: ``/dtec/task`` (``task``, default one at ``origin``
    of site ``bench``) + 90 Hz PoseStamped (a random walk from ``origin``) from bag time ``t0``."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    m = ts.types
    rng = np.random.default_rng(seed)
    n = max(10, target_bytes // 128)  # ~128 bytes per PoseStamped record incl. index (measured)
    xyz = np.cumsum(rng.normal(scale=1e-3, size=(n, 3)), axis=0) + np.array(origin)
    task = json.dumps(
        task or {"location": list(origin), "tile": "2x2", "n_cells": 1, "site": "bench", "seed": seed}
    )
    with Writer(path) as w:
        c_task = w.add_connection("/dtec/task", "std_msgs/msg/String", typestore=ts)
        c_pose = w.add_connection("/dtec/tile/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        w.write(c_task, t0, ts.serialize_ros1(m["std_msgs/msg/String"](data=task), "std_msgs/msg/String"))
        Header, Time = m["std_msgs/msg/Header"], m["builtin_interfaces/msg/Time"]
        PoseStamped, Pose = m["geometry_msgs/msg/PoseStamped"], m["geometry_msgs/msg/Pose"]
        Point, Quat = m["geometry_msgs/msg/Point"], m["geometry_msgs/msg/Quaternion"]
        q = Quat(x=0.0, y=0.0, z=0.0, w=1.0)
        for i in range(n):
            t = t0 + i * 11_111_111
            msg = PoseStamped(
                header=Header(seq=i, stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="dtec"),
                pose=Pose(position=Point(x=xyz[i, 0], y=xyz[i, 1], z=xyz[i, 2]), orientation=q),
            )
            w.write(c_pose, t, ts.serialize_ros1(msg, "geometry_msgs/msg/PoseStamped"))
    return path
