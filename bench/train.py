"""Training benchmark: the paper's Table 2 / Fig. 9 measures for D1, D2, D3, held-out comparisons, GRU vs HMM.

Datasets: by default built here by the pipeline's own stages on ``params.yaml`` (``hil demos``,
``ingest``, ``calibrate``, ``assemble`` in a scratch project: the datasets ``hil run`` trains on,
poor demos left out, each demo mapped with its site's calibration, SE(3) task transform to the
target cell). ``--datasets DIR`` uses existing ``DIR/<name>/`` datasets instead (e.g.
``data/datasets`` after ``dvc repro``).

Per dataset, with ``params.yaml``'s ``train`` section: training (reconstruction) position RMSE
after 500 epochs (the paper's measure) and its mean/variance over epochs 10..500 (Table 2),
training time for all primitives, k-fold held-out RMSE of the VAE and every baseline beside the
nearest-demonstration reference, GRU and HMM next-primitive accuracy on held-out demos, and the VAE
samples' spread in and out of sample beside the demos' own (:func:`heldout_spread`). Every model is
also scored on its own samples with no strategy given (``hil/train/scores.py``: NLL, minADE@6,
minFDE@6, the most likely strategy's RMSE, 90 % interval coverage), here on every fold
(``train.sampled_folds`` = ``train.folds``; the pipeline scores the first fold of each primitive). A
second experiment runs the sequencers on simulated multi-tile tasks (1-3 cells).

Run: ``.venv/bin/python bench/train.py [--datasets DIR] [--folds K] [--sampled-folds K] [--name N]``;
prints a table and writes ``bench/results/train.json`` (``bench/results/N.json``: e.g. an
independent build of ``bench/robustness.py --keep DIR``, ``--datasets DIR/build1/data/datasets``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
PAPER = {
    "table2_error_mean": {"D1": 0.389, "D2": 0.184, "D3": 0.0639},
    "table2_error_var": {"D1": 0.454, "D2": 0.183, "D3": 0.00885},
    "table2_time_mean": {"D1": 19.356, "D2": 19.264, "D3": 19.115},
    "vae_error_500_m": 0.000895,
    "gru_error": 0.0,
}


def write_results(name: str, out: dict[str, Any]) -> Path:
    """Write a benchmark's figures to ``bench/results/<name>.json`` and say where."""
    path = HERE / "results" / f"{name}.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"\nwrote {path}")
    return path


def heldout_spread(ds: Any, tp: Any) -> dict[str, float]:
    """The VAE's sample spread out of sample: per fold and primitive the full VAE (``tp.epochs``)
    trained on the other folds draws ``tp.samples`` samples at each held-out demo's context, plain
    (they vary as the training demos did) and predictive (``sample(predictive=True)``: the trend's own
    error too, what the rollout's ``uncertainty`` is the spread of); their RMS position spread about
    the prior mean, beside that prior mean's held-out error (m), overall and per primitive. Samples
    whose spread matches the held-out error cover where a new demonstration goes; the in-sample
    figures (``sample_spread_m`` vs ``demo_spread_m``) only say they vary as the training demos do."""
    from hil.train import SqErr, demo_folds, fit_model, fold_mask

    spread, pred, err = SqErr(), SqErr(), SqErr()
    for held in demo_folds(ds.demo_ids, tp.folds, tp.seed):
        for name, data in ds.primitives.items():
            test = fold_mask(data, held)
            if test is None:
                continue
            model = fit_model("vae", data, np.flatnonzero(~test), tp)
            mean = model.generate(data.context[test])
            for acc, predictive in ((spread, False), (pred, True)):
                smp = model.sample(data.context[test], n=tp.samples, seed=tp.seed, predictive=predictive)
                acc.add(name, smp, np.broadcast_to(mean[:, None], smp.shape))
            err.add(name, mean, data.trajs[test])
    names = list(err.n)
    return {
        "sample_spread_m": spread.total(names),
        "predictive_spread_m": pred.total(names),
        "heldout_rmse_m": err.total(names),
        "per_primitive": {
            n: {
                "sample_spread_m": spread.rmse(n),
                "predictive_spread_m": pred.rmse(n),
                "heldout_rmse_m": err.rmse(n),
            }
            for n in names
        },
    }


def in_workers(jobs: list[Any]) -> list[Any]:
    """The fits on two spawned worker processes, as the train flow's local task runner runs them
    (the outputs do not depend on it; the wall time does)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from hil.train import run_job

    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(run_job, jobs))


def build_datasets(root: Path, params: dict[str, Any] | None = None) -> Path:
    """D1-D3 built by the pipeline's own stages in a scratch project at ``root`` (the project's
    ``params.yaml``, or ``params`` as a mapping): ``hil demos``, ``hil ingest --from-lake``,
    ``hil calibrate`` (one calibration per site), ``hil assemble``; the same datasets ``hil run``
    trains on. Returns the datasets dir."""
    import os
    import shutil
    import subprocess

    if params is None:
        shutil.copy(HERE.parent / "params.yaml", root / "params.yaml")
    else:
        import yaml

        (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    env = {**os.environ, "HIL_ROOT": str(root), "AWS_EC2_METADATA_DISABLED": "true"}
    env.pop("HIL_LAKE_URL", None)
    hil = str(Path(sys.executable).with_name("hil"))
    for cmd in (
        ["demos"],
        ["ingest", "--from-lake", "--out", "data/ingested"],
        ["calibrate"],
        ["assemble", "--out", "data/datasets"],
    ):
        proc = subprocess.run([hil, *cmd], cwd=root, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"hil {' '.join(cmd)} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return root / "data" / "datasets"


def multitile_sequences(n_per: int, seed: int) -> tuple[list[list[str]], list[np.ndarray], list[int]]:
    """Simulated demos of 1-, 2- and 3-cell tasks: primitive sequences and observation rows
    (:func:`hil.skills.policy.observation` at each primitive boundary, noise-free world poses)."""
    from hil.capture.demonstrator import simulate_demo
    from hil.geometry import transform_poses
    from hil.skills.policy import observation
    from hil.task import Task

    seqs, feats, cells = [], [], []
    for k in range(3 * n_per):
        n_cells = 1 + k % 3
        task = Task((2.95, 1.5, 2.0), "2x2", n_cells=n_cells)
        d = simulate_demo(task, seed * 1000 + k, time_scale=0.5)
        starts = [t for t, _ in d.primitives] + [np.inf]
        names = [p for _, p in d.primitives]
        rows = [observation(n_cells, transform_poses(task.T_cell_world(0), d.pose_world[:1])[0])]
        for j in range(len(names)):
            # The end of primitive j is the next one's first sample (or the closing sample), seen in
            # the frame of the cell primitive j worked on, as the assembled segments are.
            end = int(np.searchsorted(d.t, starts[j + 1])) if j + 1 < len(names) else len(d.t) - 1
            c = int(d.cell[end - 1])
            rows.append(
                observation(n_cells, transform_poses(task.T_cell_world(c), d.pose_world[end : end + 1])[0])
            )
        seqs.append(names)
        feats.append(np.stack(rows))
        cells.append(n_cells)
    return seqs, feats, cells


def sequencer_experiment(tp: Any, n_per: int = 8) -> dict[str, Any]:
    """k-fold GRU vs HMM on multi-tile sequences; also the choice points: after ``level`` (adjust or
    lower: the observed offset decides) and after ``release`` (next tile or end: the same observation,
    only the history tells them apart)."""
    from hil.train import demo_folds, fit_sequencer

    seqs, feats, cells = multitile_sequences(n_per, seed=11)
    ids = [str(i) for i in range(len(seqs))]
    hits = {"gru": 0.0, "hmm": 0.0}
    total = 0
    for held in demo_folds(ids, tp.folds, tp.seed):
        te = [int(i) for i in held]
        tr = [i for i in range(len(seqs)) if i not in set(te)]
        gru = fit_sequencer("gru", [seqs[i] for i in tr], [feats[i] for i in tr], tp)
        hmm = fit_sequencer("hmm", [seqs[i] for i in tr], None, tp)
        n = sum(len(seqs[i]) + 1 for i in te)
        hits["gru"] += gru.accuracy([seqs[i] for i in te], [feats[i] for i in te]) * n
        hits["hmm"] += hmm.accuracy([seqs[i] for i in te]) * n
        total += n
    nxt = [(p, q) for s in seqs for p, q in zip(s, [*s[1:], "<end>"], strict=True)]
    return {
        "demos": len(seqs),
        "cells": sorted(set(cells)),
        "gru_accuracy": hits["gru"] / total,
        "hmm_accuracy": hits["hmm"] / total,
        "positions": sum(len(s) + 1 for s in seqs),
        "after_level": sum(p == "level" for p, _ in nxt),
        "adjusts": sum(p == "level" and q == "adjust" for p, q in nxt),
        "after_release": sum(p == "release" for p, _ in nxt),
        "next_tile": sum(p == "release" and q == "approach" for p, q in nxt),
    }


def paired(per_demo: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per baseline: mean over held-out demos of (VAE - baseline) per-demo RMSE (m) and its standard
    error (the same demos, so the demo-to-demo spread cancels): is a gap more than fold noise?"""
    out = {}
    for k, errs in per_demo.items():
        if k == "vae":
            continue
        d = np.array([per_demo["vae"][demo] - errs[demo] for demo in sorted(errs)])
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        out[k] = {"mean": float(d.mean()), "se": se, "n": len(d)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--datasets", type=Path, default=None, help="existing datasets dir (default: build D1-D3 here)"
    )
    ap.add_argument("--folds", type=int, default=None, help="override train.folds")
    ap.add_argument(
        "--sampled-folds", type=int, default=None, help="folds scored on samples (default: every fold)"
    )
    ap.add_argument(
        "--name", default="train", help="results name: bench/results/NAME.json (e.g. for another build)"
    )
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from hil.config import load_params
    from hil.threads import single_threaded
    from hil.train import heldout_sequential, load_dataset, load_sequence_pool, train_dataset

    params = load_params(HERE.parent / "params.yaml", [f"train.folds={args.folds}"] if args.folds else None)
    tp = params.train
    tp = tp.model_copy(
        update={"sampled_folds": args.sampled_folds if args.sampled_folds is not None else tp.folds}
    )
    with tempfile.TemporaryDirectory(prefix="hil-bench-train-") as tmp:
        t0 = time.perf_counter()
        ddir = args.datasets or build_datasets(Path(tmp))
        build_s = time.perf_counter() - t0
        per: dict[str, Any] = {}
        for name in ("D1", "D2", "D3"):
            ds = load_dataset(ddir / name, name)
            pool = load_sequence_pool(ds, ddir, tp.sequencer_pool)
            t = time.perf_counter()
            _, metrics, curves = train_dataset(ds, tp, pool=pool, run=in_workers)
            print(f"{name}: trained in {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
            m = metrics.to_json()
            per[name] = {
                "n_demos": m["n_demos"],
                "train_rmse_m": m["reactive"]["train_rmse_m"],
                "train_rmse_epoch_mean_m": m["reactive"]["train_rmse_epoch_mean_m"],
                "train_rmse_epoch_var_m2": m["reactive"]["train_rmse_epoch_var_m2"],
                "train_time_s": m["reactive"]["train_time_s"],
                "sample_spread_m": m["reactive"]["sample_spread_m"],
                "demo_spread_m": m["reactive"]["demo_spread_m"],
                "heldout_rmse_m": {
                    "vae": m["reactive"]["heldout_rmse_m"],
                    **{k: v["heldout_rmse_m"] for k, v in m["baselines"].items()},
                },
                "nearest_demo_rmse_m": m["reactive"]["nearest_demo_rmse_m"],
                "vae_minus_m": paired(curves["heldout"].per_demo_m),
                "sampled": m["sampled"],
                "gru_accuracy": m["sequential"]["accuracy"],
                "hmm_accuracy": m["sequential"]["hmm_accuracy"],
                "sequencer_pool_demos": m["sequential"]["pool_demos"],
                "gru_accuracy_seen": m["sequential"]["accuracy_seen"],
                "unseen_positions": m["sequential"]["unseen_positions"],
                "folds": m["folds"],
                "epochs": curves["epochs"],
                "train_rmse_vs_epoch_m": curves["train_rmse_vs_epoch_m"],
                "per_primitive": m["reactive"]["per_primitive"],
                "wall_s": time.perf_counter() - t,
            }
            with single_threaded():
                oos = heldout_spread(ds, tp)
                # The GRU from the dataset's own training demos alone, beside the pooled one.
                per[name]["gru_accuracy_own"] = (
                    heldout_sequential(ds, tp)["accuracy"]
                    if m["sequential"]["pool_demos"]
                    else m["sequential"]["accuracy"]
                )
            per[name]["heldout_sample_spread_m"] = oos["sample_spread_m"]
            per[name]["heldout_predictive_spread_m"] = oos["predictive_spread_m"]
            per[name]["heldout_spread_per_primitive"] = oos["per_primitive"]
        seq = sequencer_experiment(tp)

    mm = 1e3
    print(
        f"\nTraining benchmark (params.yaml train: epochs={tp.epochs}, latent={tp.latent_dim}, hidden={tp.hidden}, folds={tp.folds}); datasets built in {build_s:.1f} s\n"
    )
    hdr = f"{'dataset':8}{'demos':>6}{'train mm':>10}{'paper':>8}{'ep-mean mm':>11}{'ep-var mm2':>11}{'p.mean':>8}{'p.var':>8}{'time s':>8}{'p.time':>8}"
    print(hdr)
    print("-" * len(hdr))
    for n, r in per.items():
        print(
            f"{n:8}{r['n_demos']:>6}{r['train_rmse_m'] * mm:>10.3f}{PAPER['vae_error_500_m'] * mm:>8.3f}{r['train_rmse_epoch_mean_m'] * mm:>11.3f}"
            f"{r['train_rmse_epoch_var_m2'] * mm * mm:>11.3f}{PAPER['table2_error_mean'][n]:>8}{PAPER['table2_error_var'][n]:>8}"
            f"{r['train_time_s']:>8.1f}{PAPER['table2_time_mean'][n]:>8}"
        )
    print(
        "\nHeld-out position RMSE (mm), k-fold over demos; 'nearest' = closest training demo (oracle choice)"
    )
    kinds = list(next(iter(per.values()))["heldout_rmse_m"])
    hdr = f"{'dataset':8}" + "".join(f"{k:>9}" for k in kinds) + f"{'nearest':>9}{'GRU acc':>9}{'HMM acc':>9}"
    print(hdr)
    print("-" * len(hdr))
    for n, r in per.items():
        print(
            f"{n:8}"
            + "".join(f"{r['heldout_rmse_m'][k] * mm:>9.1f}" for k in kinds)
            + f"{r['nearest_demo_rmse_m'] * mm:>9.1f}{r['gru_accuracy']:>9.3f}{r['hmm_accuracy']:>9.3f}"
        )
    print(
        f"\nHeld-out on each model's own samples, no strategy given ({tp.sampled_folds} of {tp.folds} folds "
        "per primitive): NLL (nats per position) / minADE@6 / minFDE@6 / most likely strategy's RMSE (mm) / "
        "90% interval coverage"
    )
    print(
        f"{'dataset':8}{'model':>7}{'segments':>9}{'NLL':>9}{'minADE6':>9}{'minFDE6':>9}{'mode':>8}{'cov90':>7}"
    )
    for n, r in per.items():
        for k, v in r["sampled"].items():
            print(
                f"{n:8}{k:>7}{v['segments']:>9}{v['nll']:>9.1f}{v['min_ade_m'] * mm:>9.1f}{v['min_fde_m'] * mm:>9.1f}"
                f"{v['mode_rmse_m'] * mm:>8.1f}{v['coverage90']:>7.2f}"
            )
    print("\nThe skill's 90% interval coverage per primitive (target 0.85-0.95)")
    prims90 = sorted({p for r in per.values() for p in r["sampled"].get("vae", {}).get("per_primitive", {})})
    print(f"{'primitive':10}" + "".join(f"{n:>8}" for n in per))
    for p in prims90:
        cells = [r["sampled"].get("vae", {}).get("per_primitive", {}).get(p) for r in per.values()]
        print(f"{p:10}" + "".join(f"{'-':>8}" if c is None else f"{c['coverage90']:>8.2f}" for c in cells))
    print(
        f"\nSequencers learn from the dataset's training demos and those of train.sequencer_pool={tp.sequencer_pool} "
        "(the fold's held-out demos left out everywhere). GRU from the dataset's own training demos alone: "
        + ", ".join(
            f"{n} {r['gru_accuracy_own']:.3f} (pool adds {r['sequencer_pool_demos']:.0f} demos)"
            for n, r in per.items()
        )
    )
    print(
        "GRU on held-out positions up to the first step no training demo of that fold took "
        "(from there on no sequencer can know): "
        + ", ".join(
            f"{n} {r['gru_accuracy_seen']:.3f} ({r['unseen_positions']:.0f} positions after such a step)"
            for n, r in per.items()
        )
    )
    print(
        f"\nVAE samples ({tp.samples} per demo context, train.sample_prior={tp.sample_prior}): RMS spread about "
        "the prior mean beside the demos' own (mm): "
        + ", ".join(
            f"{n} {r['sample_spread_m'] * mm:.1f} vs {r['demo_spread_m'] * mm:.1f}" for n, r in per.items()
        )
        + "\nout of sample (the VAE trained per fold, samples at the held-out contexts), plain / predictive "
        "(+ the trend's own error: the rollout's uncertainty) beside the held-out error: "
        + ", ".join(
            f"{n} {r['heldout_sample_spread_m'] * mm:.1f} / {r['heldout_predictive_spread_m'] * mm:.1f} "
            f"vs {r['heldout_rmse_m']['vae'] * mm:.1f}"
            for n, r in per.items()
        )
    )
    print("\nOut of sample per primitive (mm): plain / predictive spread vs held-out error")
    prims = sorted({p for r in per.values() for p in r["heldout_spread_per_primitive"]})
    print(f"{'primitive':10}" + "".join(f"{n:>22}" for n in per))
    for p in prims:
        cells = []
        for r in per.values():
            v = r["heldout_spread_per_primitive"].get(p)
            cells.append(
                f"{'-':>22}"
                if v is None
                else f"{v['sample_spread_m'] * mm:>7.1f} /{v['predictive_spread_m'] * mm:>6.1f} vs{v['heldout_rmse_m'] * mm:>6.1f}"
            )
        print(f"{p:10}" + "".join(cells))
    print("\nVAE minus each reference, per held-out demo (mm, mean +- standard error; < 0: VAE better)")
    print(f"{'dataset':8}" + "".join(f"{k:>16}" for k in per["D1"]["vae_minus_m"]))
    for n, r in per.items():
        print(
            f"{n:8}"
            + "".join(f"{v['mean'] * mm:>+9.1f} +-{v['se'] * mm:>4.1f}" for v in r["vae_minus_m"].values())
        )
    print(
        f"\nMulti-tile sequences ({seq['demos']} simulated demos, {seq['cells']} cells, k-fold): GRU {seq['gru_accuracy']:.3f}, "
        f"HMM {seq['hmm_accuracy']:.3f} over {seq['positions']} positions; choice points: {seq['after_level']} after `level` "
        f"({seq['adjusts']} adjust, caused by the observed offset), {seq['after_release']} after `release` "
        f"({seq['next_tile']} next tile, the rest end: same observation, told apart by the history)"
    )
    d3 = per["D3"]
    checks = {
        "D3 training RMSE <= 0.9 mm": d3["train_rmse_m"] <= 0.0009,
        "VAE held-out below every baseline (D1-D3)": all(
            r["heldout_rmse_m"]["vae"] < v
            for r in per.values()
            for k, v in r["heldout_rmse_m"].items()
            if k != "vae"
        ),
        "VAE held-out below nearest-demo (D1-D3)": all(
            r["heldout_rmse_m"]["vae"] < r["nearest_demo_rmse_m"] for r in per.values()
        ),
        "GRU beats HMM (D1-D3 and multi-tile)": all(
            r["gru_accuracy"] > r["hmm_accuracy"] for r in per.values()
        )
        and seq["gru_accuracy"] > seq["hmm_accuracy"],
        "GRU 100% on held-out (D1-D3, multi-tile)": all(r["gru_accuracy"] == 1.0 for r in per.values())
        and seq["gru_accuracy"] == 1.0,
        "D3 all primitives 500 epochs <= 60 s": d3["train_time_s"] <= 60.0,
        "D3 held-out 90% interval covers 85-95%": 0.85 <= d3["sampled"]["vae"]["coverage90"] <= 0.95,
        "training error falls D1 > D2 > D3": per["D1"]["train_rmse_m"]
        > per["D2"]["train_rmse_m"]
        > d3["train_rmse_m"],
    }
    print("\nDone-when targets")
    for k, ok in checks.items():
        print(f"  [{'PASS' if ok else 'FAIL'}] {k}")
    out = {
        "machine": {"python": platform.python_version(), "cpus_used": 1, "torch_threads": 1},
        "params": params.train.model_dump(mode="json"),
        "datasets": per,
        "multitile_sequencer": seq,
        "paper": PAPER,
        "checks": checks,
        "dataset_build_s": build_s,
    }
    write_results(args.name, out)


if __name__ == "__main__":
    main()
