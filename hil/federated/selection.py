"""Dataset selection: which lake demonstrations a dataset holds, their tasks and their calibrations.

A dataset (``assemble.datasets.<name>``) declares lake queries (named demo sets and/or a free query);
:func:`select_demos` resolves them against the lake's demo records. A demo's source task (location
of its grid's upper-left corner, world frame, metres; tile; cell count; yaw, radians) comes from its
lake record, else from its ingest row. :class:`SiteCalibrations` maps DTEC-frame poses ``(n, 7)``
``(x, y, z, qx, qy, qz, qw)`` of each demo to the world with the calibration of the demo's own site.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from hil.config import AssembleConfig
from hil.federated.transforms import AssemblyError
from hil.geometry import Array
from hil.task import Task
from hil.trajectory import POSE_COLUMNS


class SiteCalibrations:
    """Maps each demo's DTEC poses to the world with the calibration of the demo's own site.

    ``by_site`` are artifacts ``{site: artifact}`` (:func:`hil.calibration.load_calibrations`),
    ``site_of`` the site of every demo to be calibrated.
    """

    def __init__(self, by_site: dict[str, dict[str, Any]], site_of: dict[str, str]) -> None:
        self.by_site, self.site_of = by_site, site_of

    def id_of(self, demo_id: str) -> str:
        return str(self.by_site[self.site_of[demo_id]]["id"])

    def used(self) -> dict[str, str]:
        """``{site: calibration id}`` of every site with a demo here."""
        return {site: str(self.by_site[site]["id"]) for site in sorted(set(self.site_of.values()))}

    def apply(self, traj: pd.DataFrame) -> Array:
        """World poses ``(n, 7)`` of the DTEC rows ``traj`` (``demo_id`` + pose columns)."""
        from hil.calibration import apply_calibration

        pose: Array = traj[POSE_COLUMNS].to_numpy(dtype=float)
        out = np.empty_like(pose)
        codes, demos = pd.factorize(traj["demo_id"])  # look up each demo of the batch once
        site = np.array([self.site_of[d] for d in demos], dtype=object)[codes]
        for s in pd.unique(site):
            rows = site == s
            out[rows] = apply_calibration(self.by_site[s], pose[rows])
        return out


def site_calibrations(
    name: str, demo_ids: Sequence[str], by_id: dict[str, Any], by_site: dict[str, dict[str, Any]]
) -> SiteCalibrations:
    """The calibration of each demo's site; :class:`AssemblyError` naming every demo whose site has
    no calibration (or that has no site), and the sites that do."""
    site_of: dict[str, str] = {}
    missing: dict[str, list[str]] = {}
    for d in demo_ids:
        site = getattr(by_id[d], "site", None)
        if site and site in by_site:
            site_of[d] = str(site)
        else:
            missing.setdefault(str(site) if site else "", []).append(d)
    if missing:
        parts = [
            f"{len(ids)} demo(s) of {'no site' if not site else f'site {site!r}'} ({', '.join(ids[:3])}"
            f"{', ...' if len(ids) > 3 else ''})"
            for site, ids in sorted(missing.items())
        ]
        raise AssemblyError(
            f"dataset {name}: no calibration for {'; '.join(parts)}; calibrations exist for sites "
            f"{sorted(by_site)}. Each demonstration needs its own room's calibration: record one there "
            "and run `hil calibrate BAG --site SITE` (a demo without a site: push it with --site)"
        )
    return SiteCalibrations(by_site, site_of)


def source_task(rec: Any, ingested_row: pd.Series | None = None) -> Task:
    """A demo's own task from its lake record (tile, location, n_cells, task yaw), else its ingest row."""
    loc = getattr(rec, "location", None)
    tile = getattr(rec, "tile", None)
    n_cells = getattr(rec, "n_cells", None)
    task_d = getattr(rec, "task", None) or {}
    if ingested_row is not None:
        if loc is None and pd.notna(ingested_row.get("location_x")):
            loc = (ingested_row["location_x"], ingested_row["location_y"], ingested_row["location_z"])
        tile = tile or ingested_row.get("tile")
        if n_cells is None and pd.notna(ingested_row.get("n_cells")):
            n_cells = int(ingested_row["n_cells"])
    if loc is None or tile is None:
        raise AssemblyError(f"demo {rec.demo_id}: no task location/tile in its lake metadata or ingest table")
    return Task(
        location=(float(loc[0]), float(loc[1]), float(loc[2])),
        tile=str(tile),
        n_cells=int(n_cells or 1),
        yaw=float(task_d.get("yaw", 0.0) or 0.0),
    )


def dataset_queries(params: AssembleConfig, name: str) -> list[dict[str, Any]]:
    """The lake queries a dataset declares: one per named demo set (its location within
    ``assemble.set_radius_m``, tile, site, demonstrator) plus the free query, if it has any filter."""
    try:
        spec = params.assemble.datasets[name]
    except KeyError:
        raise AssemblyError(
            f"dataset {name!r} is not declared in assemble.datasets {sorted(params.assemble.datasets)}"
        ) from None
    sets = {s.name: s for s in params.demos.sets}
    queries: list[dict[str, Any]] = []
    for set_name in spec.sets:
        s = sets[set_name]
        queries.append(
            {
                "set": set_name,
                "tile": s.tile,
                "near": tuple(s.location),
                "radius": params.assemble.set_radius_m,
                "site": s.site,
                "demonstrator": s.demonstrator,
            }
        )
    free = {
        "tile": spec.tile,
        "near": tuple(spec.near) if spec.near is not None else None,
        "radius": spec.radius_m if spec.near is not None else None,
        "site": spec.site,
        "demonstrator": spec.demonstrator,
    }
    if spec.demo_ids or any(v is not None for v in free.values()):
        queries.append({"set": None, **free, "demo_ids": tuple(spec.demo_ids)})
    if not queries:
        raise AssemblyError(f"assemble.datasets.{name} declares neither sets nor a query")
    return queries


def select_demos(params: AssembleConfig, name: str, records: Sequence[Any]) -> list[Any]:
    """Lake records of dataset ``name`` (union of its queries, by demo id, sorted).

    Explicit ``demo_ids`` the lake does not hold raise :class:`AssemblyError` listing them.
    """
    from hil.lake import DemoQuery, query_demos

    spec = params.assemble.datasets[name]
    held = {r.demo_id for r in records}
    missing = [d for d in spec.demo_ids if not any(h.startswith(d) for h in held)]
    if missing:
        raise AssemblyError(f"dataset {name}: demo_ids not in the lake: {missing}")
    chosen: dict[str, Any] = {}
    for q in dataset_queries(params, name):
        dq = DemoQuery(
            tile=q["tile"],
            near=q["near"],
            radius=q["radius"],
            site=q["site"],
            demonstrator=q["demonstrator"],
            demo_ids=tuple(q.get("demo_ids", ())),
        )
        for r in query_demos(records, dq):
            chosen[r.demo_id] = r
    return [chosen[k] for k in sorted(chosen)]
