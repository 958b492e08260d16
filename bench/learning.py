"""Learning curve: held-out and training error against the number of demonstrations.

Why: D1, D2 and D3 hold 5, 10 and 15 demonstrations from different sites, so their errors mix
dataset size with dataset make-up, and with 4-14 training demos per fold the models' held-out
errors tie within fold noise. Here one larger demo set (by default 64 demos at D1's location,
built by the pipeline's own stages: ``hil demos``, ``ingest``, ``calibrate``, ``assemble``) is split
once into a fixed test set and a training pool; each model is trained on random subsets of the
pool of growing size and scored on the same test demos. The curve shows how far each model's
held-out error falls with data and where it levels off: the demonstrator's own variability
(per-demo speed habits, the tilt chosen for the insert, how far the tile is put down off centre),
which nothing in the task or the start state predicts.

Per size: held-out position RMSE over all primitives (mean over ``--repeats`` subsets, with the
standard error over subsets) of the VAE (its prior mean: the centred decoder maps it exactly to the
closed-form context trend, so no network is trained for it), each baseline and the nearest
training demo; VAE minus PPCA paired over the same subsets; and the VAE's training
(reconstruction) RMSE after ``train.epochs`` epochs on the first subset.

Run: ``.venv/bin/python bench/learning.py [--demos 64] [--test 16] [--repeats 5]``; prints a table
and writes ``bench/results/learning.json``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from train import build_datasets, write_results  # noqa: E402

KINDS = ("vae", "ppca", "mean", "gmr")


def learning_params(n_demos: int) -> dict[str, Any]:
    """``params.yaml`` with one demo set of ``n_demos`` at D1's location and one dataset ``L`` of it."""
    import yaml

    p = yaml.safe_load((HERE.parent / "params.yaml").read_text())
    d1 = next(s for s in p["demos"]["sets"] if s["name"] == "d1")
    p["demos"]["sets"] = [{**copy.deepcopy(d1), "name": "curve", "count": int(n_demos), "seed": 101}]
    target = p["assemble"]["datasets"]["D1"]
    p["assemble"]["datasets"] = {"L": {**copy.deepcopy(target), "sets": ["curve"]}}
    p["train"]["datasets"] = ["L"]
    p["execute"]["datasets"] = ["L"]
    return p


def subset(ds: Any, keep: set[str]) -> dict[str, Any]:
    """Per primitive, the segments of the demos in ``keep``."""
    out = {}
    for name, data in ds.primitives.items():
        m = np.isin(data.demo_ids, sorted(keep))
        out[name] = dataclasses.replace(
            data,
            trajs=np.ascontiguousarray(data.trajs[m]),
            context=np.ascontiguousarray(data.context[m]),
            demo_ids=data.demo_ids[m],
            durations=data.durations[m],
        )
    return out


def heldout(prims: dict[str, Any], test: list[str], tp: Any, kinds: tuple[str, ...]) -> dict[str, float]:
    """Position RMSE (m) on the ``test`` demos, pooled over primitives, per model and nearest demo."""
    from hil.train.fits import SqErr, _heldout_fit

    err = {k: SqErr() for k in [*kinds, "nearest_demo"]}
    names = []
    for name, data in prims.items():
        te = np.isin(data.demo_ids, test)
        if not te.any() or (~te).sum() < 2:
            continue
        preds, _ = _heldout_fit(data, test, kinds, tp, val=False)
        for k, p in preds.items():
            err[k].add(name, p, data.trajs[te])
        names.append(name)
    return {k: e.total(names) for k, e in err.items()}


def train_rmse(prims: dict[str, Any], tp: Any) -> tuple[float, float]:
    """The VAE's reconstruction RMSE (m) over all primitives after ``tp.epochs`` and the time (s)."""
    from hil.train import SqErr, fit_model

    err, names, t0 = SqErr(), [], time.perf_counter()
    for name, data in prims.items():
        if len(data.trajs) < 2:
            continue
        m = fit_model("vae", data, np.arange(len(data.trajs)), tp)
        err.add(name, m.reconstruct(data.trajs, data.context), data.trajs)
        names.append(name)
    return err.total(names), time.perf_counter() - t0


def std_err(a: np.ndarray) -> float:
    """Standard error of the mean of ``a`` (NaN for fewer than two values)."""
    return float(a.std(ddof=1) / np.sqrt(len(a))) if len(a) > 1 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=64, help="demos in the set (before poor ones are dropped)")
    ap.add_argument("--test", type=int, default=16, help="test demos, held out at every size")
    ap.add_argument("--repeats", type=int, default=5, help="random training subsets per size")
    ap.add_argument(
        "--sizes", type=str, default="4,9,14,24,36", help="training set sizes (the whole pool is added)"
    )
    ap.add_argument("--no-gmr", action="store_true", help="leave GMR out (its EM is the slow part)")
    ap.add_argument(
        "--dataset", type=Path, default=None, help="an existing dataset dir (default: build one here)"
    )
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from hil.config import load_params
    from hil.train import load_dataset

    tp = load_params(HERE.parent / "params.yaml").train
    kinds = tuple(k for k in KINDS if not (args.no_gmr and k == "gmr"))
    with tempfile.TemporaryDirectory(prefix="hil-bench-learning-") as tmp:
        t0 = time.perf_counter()
        if args.dataset is None:
            ddir = build_datasets(Path(tmp), learning_params(args.demos))
            # With a single declared dataset, `hil assemble --out` is that dataset's own directory.
            ds = load_dataset(ddir / "L" if (ddir / "L").is_dir() else ddir, "L")
        else:
            ds = load_dataset(args.dataset, args.dataset.name)
        build_s = time.perf_counter() - t0
    ids = sorted(ds.demo_ids)
    rng = np.random.default_rng(0)
    perm = [ids[i] for i in rng.permutation(len(ids))]
    test, pool = perm[: args.test], perm[args.test :]
    if len(pool) < 2:
        raise SystemExit(
            f"{len(ids)} usable demos leave a training pool of {len(pool)} beside {len(test)} test demos"
        )
    sizes = sorted({*(n for n in (int(s) for s in args.sizes.split(",")) if 2 <= n < len(pool)), len(pool)})
    print(
        f"{len(ids)} usable demos ({args.demos} recorded): {len(test)} test, pool {len(pool)}",
        file=sys.stderr,
    )

    rows = []
    for n in sizes:
        t = time.perf_counter()
        reps = []
        for r in range(args.repeats if n < len(pool) else 1):
            pick = [pool[i] for i in np.random.default_rng(1000 * n + r).permutation(len(pool))[:n]]
            reps.append(heldout(subset(ds, set(pick) | set(test)), test, tp, kinds))
        first = [pool[i] for i in np.random.default_rng(1000 * n).permutation(len(pool))[:n]]
        tr, tr_s = train_rmse(subset(ds, set(first)), tp)
        keys = [*kinds, "nearest_demo"]
        arr = {k: np.array([e[k] for e in reps]) for k in keys}
        diff = arr["vae"] - arr["ppca"]
        rows.append(
            {
                "n_train": n,
                "subsets": len(reps),
                "heldout_rmse_m": {k: float(arr[k].mean()) for k in keys},
                "heldout_se_m": {k: std_err(arr[k]) for k in keys},
                "vae_minus_ppca_m": {"mean": float(diff.mean()), "se": std_err(diff)},
                "train_rmse_m": tr,
                "train_time_s": tr_s,
                "wall_s": time.perf_counter() - t,
            }
        )
        print(f"n={n}: done in {rows[-1]['wall_s']:.0f} s", file=sys.stderr, flush=True)

    mm = 1e3
    print(f"held-out position RMSE (mm) on {len(test)} fixed test demos, mean +- SE over training subsets")
    head = "".join(f"{k:>15}" for k in [*kinds, "nearest_demo"])
    print(f"{'n train':>7} {'subsets':>7}{head}{'vae-ppca':>15}{'train mm':>10}")
    for row in rows:
        h, s = row["heldout_rmse_m"], row["heldout_se_m"]
        cells = "".join(f"{h[k] * mm:>9.1f} +-{s[k] * mm:>4.1f}" for k in [*kinds, "nearest_demo"])
        d = row["vae_minus_ppca_m"]
        print(
            f"{row['n_train']:>7} {row['subsets']:>7}{cells}"
            f"{d['mean'] * mm:>+9.1f} +-{d['se'] * mm:>4.1f}{row['train_rmse_m'] * mm:>10.3f}"
        )
    out = {
        "machine": platform.platform(),
        "demos_recorded": args.demos,
        "demos_usable": len(ids),
        "test_demos": len(test),
        "build_s": build_s,
        "rows": rows,
        "params": tp.model_dump(mode="json"),
    }
    write_results("learning", out)


if __name__ == "__main__":
    main()
