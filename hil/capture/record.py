"""The ``demos`` stage: record the demonstration sets declared in ``params.yaml`` and push them to the lake.

This is the embedded stand-in for workers demonstrating in the training environment: each declared
set (``demos.sets``) is simulated, written as bags under ``incoming/<set>/`` and pushed to the lake
(write-once, content-addressed, so re-running pushes nothing new). Every site of the sets gets its
own calibration recording, in that site's room, at ``incoming/calibration/<site>.bag``.
"""

from __future__ import annotations

import zlib
from pathlib import Path

from hil.config import DemoSet, DemosParams
from hil.task import Task


def _set_task(s: DemoSet) -> Task:
    return Task(location=s.location, tile=s.tile, n_cells=s.n_cells)


def record_set(d: DemosParams, s: DemoSet, out_dir: Path, count: int | None = None) -> list[Path]:
    """Simulate one demo set and write its bags to ``out_dir``; returns the bag paths, in order."""
    from hil.capture.bags import write_demo_bag
    from hil.capture.demonstrator import simulate_set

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


def calibration_seed(seed: int, site: str) -> int:
    """The recording seed of ``site``'s calibration: ``demos.calibration.seed`` combined with the site
    name, so two sites' recordings never share their noise."""
    return zlib.crc32(f"{seed}:{site}".encode())


def calibration_bag_path(fmt: str, out_dir: Path, site: str) -> Path:
    """Where ``site``'s calibration recording in bag format ``fmt`` is written under ``out_dir``:
    ``<site>.bag`` (ros1) or the ``<site>`` directory (ros2, mcap)."""
    return Path(out_dir) / (f"{site}.bag" if fmt == "ros1" else site)


def record_calibration(
    d: DemosParams, out_dir: Path, site: str, location: tuple[float, float, float] | None = None
) -> Path:
    """Simulate ``site``'s calibration recording (4 corners + centre, in that site's room) as one bag.

    ``location`` (world, m) defaults to :meth:`hil.config.DemosParams.calibration_location`.
    """
    from hil.capture.bags import write_calibration_bag
    from hil.capture.calibration_sim import simulate_calibration

    c = d.calibration
    loc = location if location is not None else d.calibration_location(site)
    rec = simulate_calibration(
        Task(location=loc, tile=c.tile),
        readings=c.readings,
        seed=calibration_seed(c.seed, site),
        noise=d.noise,
        dtec=d.dtec,
        outlier_rate=c.outlier_rate,
        hold_rotation_deg=c.hold_rotation_deg,
        site=site,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_calibration_bag(rec, calibration_bag_path(d.format, out_dir, site), d.format, overwrite=True)


def record_calibrations(d: DemosParams, out_dir: Path) -> dict[str, Path]:
    """One calibration recording per site of ``demos.sets`` into ``out_dir``: ``{site: bag path}``."""
    return {site: record_calibration(d, out_dir, site) for site in d.sites()}
