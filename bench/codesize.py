"""Module and function sizes of the library (an ``ast`` count): how easy the code is to change.

Run: ``.venv/bin/python bench/codesize.py [--root DIR]`` (default: this checkout's ``hil/`` and
``flows/``). Prints the modules over 500 lines, the functions over 60 lines and those taking more
than 8 parameters, with the totals, and writes the same figures to ``bench/results/codesize.json``.
Lines are source lines of the node (``end_lineno - lineno + 1``), docstrings and comments included.
"""

from __future__ import annotations

import argparse
import ast
import json
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "codesize.json"
MODULE_LIMIT, FUNCTION_LIMIT, PARAM_LIMIT = 500, 60, 8


def measure(root: Path) -> dict[str, Any]:
    modules, functions = [], []
    for pkg in ("hil", "flows"):
        for path in sorted((root / pkg).rglob("*.py")):
            rel = str(path.relative_to(root))
            text = path.read_text()
            tree = ast.parse(text)
            modules.append({"module": rel, "lines": len(text.splitlines())})
            for node in ast.walk(tree):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    a = node.args
                    n_params = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs)
                    n_params -= int(bool(a.args) and a.args[0].arg in ("self", "cls"))
                    functions.append(
                        {
                            "function": f"{rel}:{node.name}",
                            "lines": node.end_lineno - node.lineno + 1,  # type: ignore[operator]
                            "params": n_params,
                        }
                    )
    total = sum(m["lines"] for m in modules)
    big = sorted((m for m in modules if m["lines"] > MODULE_LIMIT), key=lambda m: -m["lines"])
    long_fns = sorted((f for f in functions if f["lines"] > FUNCTION_LIMIT), key=lambda f: -f["lines"])
    wide = sorted((f for f in functions if f["params"] > PARAM_LIMIT), key=lambda f: -f["params"])
    return {
        "modules": len(modules),
        "lines": total,
        "largest_module_lines": max(m["lines"] for m in modules),
        f"modules_over_{MODULE_LIMIT}": len(big),
        f"share_in_modules_over_{MODULE_LIMIT}": round(sum(m["lines"] for m in big) / total, 3),
        "functions": len(functions),
        f"functions_over_{FUNCTION_LIMIT}_lines": len(long_fns),
        "functions_over_80_lines": sum(f["lines"] > 80 for f in functions),
        f"functions_over_{PARAM_LIMIT}_params": len(wide),
        "big_modules": big,
        "long_functions": long_fns,
        "wide_functions": wide,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=ROOT)
    ap.add_argument("--no-write", action="store_true", help="print only (e.g. for another checkout)")
    args = ap.parse_args()
    res = measure(args.root)
    for k, v in res.items():
        if not isinstance(v, list):
            print(f"{k:<32} {v}")
    print(f"\nmodules over {MODULE_LIMIT} lines:")
    for m in res["big_modules"]:
        print(f"  {m['lines']:>5}  {m['module']}")
    print(f"functions over {FUNCTION_LIMIT} lines:")
    for f in res["long_functions"]:
        print(f"  {f['lines']:>5}  {f['function']}")
    print(f"functions over {PARAM_LIMIT} parameters:")
    for f in res["wide_functions"]:
        print(f"  {f['params']:>5}  {f['function']}")
    if not args.no_write:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(res, indent=1))
        print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
