"""The ``demos`` stage: record the demonstration sets declared in ``params.yaml`` and push them to the lake.

This is the embedded stand-in for workers demonstrating in the training environment: each declared
set (``demos.sets``) is simulated, written as bags under ``incoming/<set>/`` and pushed to the lake
(write-once, content-addressed, so re-running pushes nothing new). The calibration recording goes to
``incoming/calibration/``.
"""

from __future__ import annotations

from pathlib import Path

from hil.config import DemoSet, Params
from hil.task import Task


def _set_task(s: DemoSet) -> Task:
    return Task(location=s.location, tile=s.tile, n_cells=s.n_cells)


def record_set(params: Params, s: DemoSet, out_dir: Path, count: int | None = None) -> list[Path]:
    """Simulate one demo set and write its bags to ``out_dir``; returns the bag paths, in order."""
    from hil.capture.bags import write_demo_bag
    from hil.capture.demonstrator import simulate_set

    d = params.demos
    demos = simulate_set(
        _set_task(s),
        count=count if count is not None else s.count,
        seed=s.seed,
        poor_share=d.poor_share,
        noise=d.noise,
        dtec=d.dtec,
        demonstrator=s.demonstrator,
        site=s.site,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = {"ros1": ".bag", "ros2": "", "mcap": ""}[d.format]
    paths = []
    # Names carry no quality tag: quality is judged from the bag's own /dtec/collision signal.
    for k, demo in enumerate(demos):
        paths.append(write_demo_bag(demo, out_dir / f"{s.name}-{k:03d}{suffix}", d.format, overwrite=True))
    return paths


def record_calibration(params: Params, out_dir: Path) -> Path:
    """Simulate the calibration recording (4 corners + centre) and write it as one bag."""
    from hil.capture.bags import write_calibration_bag
    from hil.capture.demonstrator import simulate_calibration

    d = params.demos
    c = d.calibration
    rec = simulate_calibration(
        Task(location=c.location, tile=c.tile),
        readings=c.readings,
        seed=c.seed,
        noise=d.noise,
        dtec=d.dtec,
        outlier_rate=c.outlier_rate,
        hold_rotation_deg=c.hold_rotation_deg,
        site=c.site,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = ".bag" if d.format == "ros1" else ""
    return write_calibration_bag(rec, out_dir / f"calibration{suffix}", d.format, overwrite=True)
