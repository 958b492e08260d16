"""The report's failed trials: every failed execution trial with its reason, and the key frame the
execute stage rendered for it (pybullet, ``frames/trialNNN_*.png`` beside ``execution.json``)."""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path
from typing import Any

from hil.report.tables import html_table


def _key_frame(task_dir: Path, trial: int) -> Path | None:
    """Trial ``trial``'s failure frame under ``task_dir/frames``, else its last rendered frame, or None."""
    key = task_dir / "frames" / f"trial{trial:03d}_failure.png"
    shots = [key] if key.is_file() else sorted((task_dir / "frames").glob(f"trial{trial:03d}_*.png"))
    return shots[-1] if shots else None


def failed_trials(evals: Path, limit: int | None = None) -> list[dict[str, Any]]:
    """Failed trials of every ``execution.json`` under ``evals``, task by task in trial order (at most
    ``limit``): dataset, location, trial, reason, detail, and the key frame the execute stage rendered
    for it (``frames/trialNNN_failure.png``, else the last ``--render`` frame of that trial) or None."""
    out: list[dict[str, Any]] = []
    for f in sorted(evals.glob("*/*/execution.json")):
        doc = json.loads(f.read_text())
        for r in doc.get("records", []):
            if not r.get("success"):
                n = int(r["trial"])
                out.append(
                    {
                        "dataset": f.parent.parent.name,
                        "location": f.parent.name,
                        "trial": n,
                        "reason": r.get("reason"),
                        "detail": r.get("detail", ""),
                        "frame": _key_frame(f.parent, n),
                    }
                )
    return out if limit is None else out[:limit]


def _key_frame_figure(f: dict[str, Any], img: Path) -> str:
    """Copy failed trial ``f``'s key frame into ``img``; its captioned ``<figure>``."""
    ds, loc = f["dataset"], f["location"]
    dest = img / f"fail_{ds}_{loc}_{f['trial']:03d}.png"
    shutil.copyfile(f["frame"], dest)
    caption = f"{ds} / {loc}, trial {f['trial']}: {f['reason']} {f['detail']}".strip()
    return (
        f"<figure><img src='img/{html.escape(dest.name)}' alt='key frame of trial {f['trial']}'"
        f" style='max-width:420px'><figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def failed_trials_html(fails: list[dict[str, Any]], img: Path) -> list[str]:
    """The report's failed-trials section: per task a table of every failed trial and its reason,
    then the key frames (copied into ``img``), each captioned with its trial and reason."""
    if not fails:
        return ["<p>None.</p>"]
    parts: list[str] = []
    tasks = sorted({(f["dataset"], f["location"]) for f in fails})
    for ds, loc in tasks:
        mine = [f for f in fails if (f["dataset"], f["location"]) == (ds, loc)]
        parts.append(f"<h4>{html.escape(ds)} / {html.escape(loc)}: {len(mine)} failed trials</h4>")
        rows = [[f["trial"], f["reason"], f["detail"], "below" if f["frame"] else "-"] for f in mine]
        parts.append(html_table(["trial", "reason", "detail", "key frame"], rows))
        parts += [_key_frame_figure(f, img) for f in mine if f["frame"] is not None]
    return parts
