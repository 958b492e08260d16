"""Robustness over dataset builds: the held-out comparison of D1, D2 and D3 repeated on independent
recordings.

Why: ``bench/train.py`` measures one build of the datasets (``params.yaml``'s demo seeds). With 5-15
demos a few centimetres of one demonstrator's habit can decide which model is lower, so a single
build cannot tell a model's edge from the luck of that build's recordings. Here the whole data side
is rebuilt ``--builds`` times by the pipeline's own stages (``hil demos``, ``ingest``,
``calibrate``, ``assemble``): build 0 on ``params.yaml`` as it is, build ``k`` with every demo set's
seed and the calibration seed moved by ``100 k`` (new recordings of the same tasks by the same
simulated demonstrators, same noise model). Everything else is ``params.yaml``.

Per build and dataset: the k-fold held-out position RMSE of the VAE and every baseline beside the
nearest-demonstration reference (``hil.train.heldout_reactive``, the figures of ``hil train``), the
VAE's training (reconstruction) RMSE (``hil.train.train_policy``), and the GRU's and HMM's held-out
next-primitive accuracy with the number of positions after a step no training demo of the fold
took (``hil.train.heldout_sequential``). Summary per dataset: the mean over builds, in how many
builds the VAE is below each reference, the VAE's paired gap to each (mean over builds and its
standard error), and in how many builds the training error falls from D1 to D2 to D3.

Run: ``.venv/bin/python bench/robustness.py [--builds 7] [--keep DIR] [--set train.KEY=VALUE ...]``
(``--keep`` keeps the builds under ``DIR`` and reuses those already there; ``--only K`` evaluates
only build ``K``, into ``robustness-buildK.json``; ``--set`` tries a change
of the ``train`` section over the same builds before it goes into ``params.yaml``); prints a table
and writes ``bench/results/robustness.json`` (with ``--set``: ``robustness-<key>-<value>....json``,
so the figures of ``params.yaml`` are not overwritten).
"""

from __future__ import annotations

import argparse
import platform
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from train import build_datasets, write_results  # noqa: E402

DATASETS = ("D1", "D2", "D3")
SEED_STEP = 100


def build_params(k: int) -> dict[str, Any]:
    """``params.yaml`` with every demo set's seed and the calibration seed moved by ``100 k``."""
    import yaml

    p = yaml.safe_load((HERE.parent / "params.yaml").read_text())
    for s in p["demos"]["sets"]:
        s["seed"] = int(s["seed"]) + SEED_STEP * k
    p["demos"]["calibration"]["seed"] = int(p["demos"]["calibration"]["seed"]) + SEED_STEP * k
    return p


def datasets_of(root: Path, k: int) -> Path:
    """The datasets dir of build ``k`` under ``root``: reused if complete, else built there."""
    ddir = root / f"build{k}" / "data" / "datasets"
    if all((ddir / n / "manifest.json").is_file() for n in DATASETS):
        return ddir
    (root / f"build{k}").mkdir(parents=True, exist_ok=True)
    return build_datasets(root / f"build{k}", build_params(k))


def evaluate(ddir: Path, tp: Any) -> dict[str, Any]:
    """Held-out reactive and sequential figures of D1-D3 in ``ddir``."""
    from hil.skills.base import MODELS
    from hil.train import load_dataset, load_sequence_pool, train_dataset

    out = {}
    for name in DATASETS:
        ds = load_dataset(ddir / name, name)
        pool = load_sequence_pool(ds, ddir, tp.sequencer_pool)
        _, metrics, curves = train_dataset(ds, tp, list(MODELS), pool=pool)
        rea = curves["heldout"].rmse_m
        seq = metrics.sequential.__dict__
        out[name] = {
            "n_demos": len(ds.demo_ids),
            "train_rmse_m": metrics.reactive.train_rmse_m,
            "heldout_rmse_m": rea,
            "adjusts": sum("adjust" in s for s in ds.sequences),
            **{k: seq[k] for k in ("accuracy", "hmm_accuracy", "accuracy_seen", "unseen_positions")},
        }
    return out


def summary(builds: list[dict[str, Any]]) -> dict[str, Any]:
    """Per dataset and reference: mean over builds, VAE-lower count, paired VAE gap (mean, SE)."""
    out: dict[str, Any] = {}
    for name in DATASETS:
        rows = [b["datasets"][name] for b in builds]
        refs = [k for k in rows[0]["heldout_rmse_m"] if k != "vae"]
        vae = np.array([r["heldout_rmse_m"]["vae"] for r in rows])
        per: dict[str, Any] = {"vae": {"mean_m": float(vae.mean())}}
        for k in refs:
            v = np.array([r["heldout_rmse_m"][k] for r in rows])
            gap = vae - v
            per[k] = {
                "mean_m": float(v.mean()),
                "vae_lower": int(np.sum(gap < 0)),
                "gap_mean_m": float(gap.mean()),
                "gap_se_m": float(gap.std(ddof=1) / np.sqrt(len(gap))) if len(gap) > 1 else float("nan"),
            }
        out[name] = {
            "models": per,
            "gru_accuracy_mean": float(np.mean([r["accuracy"] for r in rows])),
            "gru_perfect": int(sum(r["accuracy"] == 1.0 for r in rows)),
            "gru_perfect_seen": int(sum(r["accuracy_seen"] == 1.0 for r in rows)),
            "hmm_accuracy_mean": float(np.mean([r["hmm_accuracy"] for r in rows])),
            "builds_with_lone_adjust": int(sum(r["adjusts"] == 1 for r in rows)),
            "train_rmse_mean_m": float(np.mean([r["train_rmse_m"] for r in rows])),
        }
    falls = [
        b["datasets"]["D1"]["train_rmse_m"]
        > b["datasets"]["D2"]["train_rmse_m"]
        > b["datasets"]["D3"]["train_rmse_m"]
        for b in builds
    ]
    return {"datasets": out, "train_rmse_falls_d1_d2_d3": int(sum(falls))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--builds", type=int, default=7, help="dataset builds (build 0 = params.yaml)")
    ap.add_argument("--keep", type=Path, default=None, help="keep (and reuse) the builds under this dir")
    ap.add_argument(
        "--only",
        type=int,
        action="append",
        default=[],
        metavar="K",
        help="evaluate only build K of the --builds (repeatable; a re-check of particular builds)",
    )
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="train.KEY=VALUE",
        help="override a train parameter for the evaluation (repeatable)",
    )
    args = ap.parse_args()
    if args.builds < 2:
        raise SystemExit("--builds must be at least 2 (a spread over one build is not defined)")
    bad = [k for k in args.only if not 0 <= k < args.builds]
    if bad:
        raise SystemExit(f"--only {bad}: builds are 0..{args.builds - 1}")
    for o in args.overrides:
        # Builds are reused by --keep whatever made them, so only the evaluation may change here.
        if not o.startswith("train.") or "=" not in o:
            raise SystemExit(f"--set {o!r}: only train.KEY=VALUE overrides (the data side is the builds')")

    import torch

    torch.set_num_threads(1)
    from hil.config import load_params

    tp = load_params(HERE.parent / "params.yaml", args.overrides).train
    builds: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="hil-bench-robustness-") as tmp:
        root = args.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        for k in args.only or range(args.builds):
            t0 = time.perf_counter()
            ddir = datasets_of(root, k)
            t1 = time.perf_counter()
            res = evaluate(ddir, tp)
            builds.append({"build": k, "seed_offset": SEED_STEP * k, "datasets": res, "build_s": t1 - t0})
            builds[-1]["eval_s"] = time.perf_counter() - t1
            print(
                f"build {k}: datasets {t1 - t0:.0f} s, evaluation {builds[-1]['eval_s']:.0f} s",
                file=sys.stderr,
                flush=True,
            )
    summ = summary(builds)

    mm = 1e3
    kinds = list(builds[0]["datasets"]["D1"]["heldout_rmse_m"])
    print(f"\nHeld-out position RMSE (mm) over {len(builds)} builds of D1-D3 (demo seeds + 100 k)\n")
    hdr = f"{'build':>5} {'dataset':8}{'demos':>6}" + "".join(f"{k:>13}" for k in kinds)
    hdr += f"{'train mm':>9}{'GRU acc':>9}{'HMM acc':>9}{'adjusts':>8}"
    print(hdr)
    print("-" * len(hdr))
    for b in builds:
        for name, r in b["datasets"].items():
            print(
                f"{b['build']:>5} {name:8}{r['n_demos']:>6}"
                + "".join(f"{r['heldout_rmse_m'][k] * mm:>13.1f}" for k in kinds)
                + f"{r['train_rmse_m'] * mm:>9.3f}{r['accuracy']:>9.3f}{r['hmm_accuracy']:>9.3f}{r['adjusts']:>8}"
            )
    refs = [k for k in kinds if k != "vae"]
    print(
        "\nPer dataset over builds: mean RMSE (mm); 'lower' = builds where the VAE is below the reference;"
        "\n'gap' = VAE minus reference, mean over builds +- its standard error (mm; < 0: VAE better)"
    )
    hdr = f"{'dataset':8}{'vae':>7}" + "".join(f"{k:>26}" for k in refs)
    print(hdr)
    print("-" * len(hdr))
    for name, s in summ["datasets"].items():
        m = s["models"]
        cells = "".join(
            f"{m[k]['mean_m'] * mm:>7.1f} {m[k]['vae_lower']:>2}/{len(builds)} "
            f"{m[k]['gap_mean_m'] * mm:>+6.1f} +-{m[k]['gap_se_m'] * mm:>4.1f}"
            for k in refs
        )
        print(f"{name:8}{m['vae']['mean_m'] * mm:>7.1f}{cells}")
    print("\nSequencers over builds")
    for name, s in summ["datasets"].items():
        print(
            f"  {name}: GRU mean {s['gru_accuracy_mean']:.3f} (100 % in {s['gru_perfect']}/{len(builds)} builds, "
            f"100 % up to an unseen step in {s['gru_perfect_seen']}/{len(builds)}), HMM mean "
            f"{s['hmm_accuracy_mean']:.3f}; builds with a single `adjust` demo (unseen by the fold that holds "
            f"it out, unless train.sequencer_pool holds another): {s['builds_with_lone_adjust']}"
        )
    print(
        "\nTraining (reconstruction) RMSE after train.epochs, mean over builds: "
        + ", ".join(f"{n} {s['train_rmse_mean_m'] * mm:.3f} mm" for n, s in summ["datasets"].items())
        + f"; falls D1 > D2 > D3 in {summ['train_rmse_falls_d1_d2_d3']}/{len(builds)} builds"
    )
    out = {
        "machine": {"python": platform.python_version(), "cpus_used": 1, "torch_threads": 1},
        "params": tp.model_dump(mode="json"),
        "overrides": args.overrides,
        "seed_step": SEED_STEP,
        "builds": builds,
        "summary": summ,
    }
    name = ["robustness", *(re.sub(r"[^\w.]+", "-", o[6:]) for o in args.overrides)]
    write_results("-".join(name + [f"build{k}" for k in args.only]), out)


if __name__ == "__main__":
    main()
