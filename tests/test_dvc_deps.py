"""dvc.yaml cannot drift from the code: each stage depends on exactly the modules it runs and the
params it reads.

- **Code.** A stage's command runs its flow (``flows/<stage>.py``). Its code deps are that module's
  import closure within the project (``hil/`` and ``flows/``): every module it imports, at module level
  or inside a function, transitively, plus the packages' ``__init__`` files those imports run. Imports
  under ``if TYPE_CHECKING:`` are not followed (they never run). The CLI (``hil/cli``) only parses
  arguments and is not part of any stage's outputs.
- **Params.** A flow hands the library the sections it needs (``params.execute``,
  ``params.demos.calibration``, ...). Every chain of attributes on ``params`` in the flow module names
  what the stage reads; its DVC params are the leaves of params.yaml under those chains, less the keys
  that cannot change an output (:data:`NOT_OUTPUT_AFFECTING`).

Both lists in dvc.yaml must equal what this module computes: a missing dependency makes a stage
silently stale, an extra one reruns it for nothing. The failure message lists both differences.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import yaml

PROJECT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "flows")
# Stages whose command is not a flow of the same name.
ENTRY = {"report": "flows/report.py"}
# Files a stage reads besides Python modules (the robot model is data to the execute stage).
DATA_DEPS = {"execute": {"hil/robots/kuka_kr120"}, "report": {"hil/robots/kuka_kr120"}}
# Keys that change how fast or where a stage runs, never what it writes.
NOT_OUTPUT_AFFECTING = {
    "lake.retries",
    "lake.timeout_s",
    "lake.workers",
    "lake.cache_dir",
    "lake.min_demos",
    "lake.near_radius_m",
    "runtime",
}
MAPPING_LEAVES = {"assemble.datasets", "execute.locations", "demos.calibration.locations"}


def module_file(name: str) -> Path | None:
    """The project file of dotted module ``name`` (a module or a package's ``__init__``), or None."""
    parts = name.split(".")
    if parts[0] not in PACKAGES:
        return None
    base = PROJECT.joinpath(*parts)
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def module_name(path: Path) -> str:
    rel = path.relative_to(PROJECT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                skip.update(id(n) for n in ast.walk(sub))
    return skip


def imports_of(path: Path) -> set[str]:
    """Dotted names of the project modules ``path`` imports anywhere (TYPE_CHECKING blocks aside)."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_nodes(tree)
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import submodule`
    return {m for m in out if module_file(m) is not None}


def closure(entry: Path) -> set[Path]:
    """``entry`` and every project module it imports, transitively, with their packages' __init__."""
    todo, seen = [module_name(entry)], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        parts = name.split(".")
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)))  # parent packages run first
        f = module_file(name)
        if f is not None:
            todo.extend(imports_of(f) - seen)
    return {f for n in seen if (f := module_file(n)) is not None}


# Calls that take the whole params without reading a section for an output: they resolve the run's
# params or flatten them for the run record (MLflow).
WHOLE_PARAMS_OK = {"resolve_params", "mlflow_params", "task_params"}


def params_chains(path: Path) -> set[str]:
    """Every maximal chain of attributes on a name ``params`` in ``path``: ``params.execute.robot``
    gives ``execute.robot``. The bare ``params`` handed to a call (other than the
    :data:`WHOLE_PARAMS_OK` ones) gives ``""``: that call may read every section."""
    tree = ast.parse(path.read_text())
    parents: dict[int, ast.AST] = {}
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            parents[id(child)] = node

    def chain(node: ast.AST) -> list[str] | None:
        if isinstance(node, ast.Name) and node.id == "params":
            return ["params"]
        if isinstance(node, ast.Attribute):
            inner = chain(node.value)
            return None if inner is None else [*inner, node.attr]
        return None

    def called(node: ast.AST) -> str | None:
        parent = parents.get(id(node))
        if isinstance(parent, ast.keyword):
            parent = parents.get(id(parent))
        if isinstance(parent, ast.Call) and node is not parent.func:
            f = parent.func
            return f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else "?"
        return None

    chains: set[str] = set()
    for node in ast.walk(tree):
        c = chain(node)
        if c is None:
            continue
        parent = parents.get(id(node))
        if isinstance(parent, ast.Attribute) and chain(parent) is not None:
            continue  # not maximal
        if len(c) == 1:
            name = called(node)
            if name is not None and name not in WHOLE_PARAMS_OK:
                chains.add("")
            continue
        chains.add(".".join(c[1:]))
    return chains


def _resolve(chain: str, tree: dict[str, object]) -> str:
    """The longest prefix of ``chain`` that names a params field (a method such as
    ``demos.sites()`` reads its whole section)."""
    parts, node, kept = chain.split(".") if chain else [], tree, []
    for part in parts:
        if not isinstance(node, dict) or part not in node:
            break
        kept.append(part)
        node = node[part]
    return ".".join(kept)


def leaves(d: object, prefix: str = "") -> list[str]:
    if isinstance(d, dict) and prefix not in MAPPING_LEAVES:
        return [leaf for k, v in d.items() for leaf in leaves(v, f"{prefix}.{k}" if prefix else k)]
    return [prefix]


def _stages() -> dict[str, dict[str, object]]:
    return yaml.safe_load((PROJECT / "dvc.yaml").read_text())["stages"]


def _param_tree() -> dict[str, object]:
    """params.yaml with every section of the typed params filled in (defaults included)."""
    from hil.config import load_params

    return load_params(PROJECT / "params.yaml").model_dump(mode="json")


def _under(leaf: str, chains: set[str]) -> bool:
    return any(c == "" or leaf == c or leaf.startswith(f"{c}.") or c.startswith(f"{leaf}.") for c in chains)


@pytest.mark.parametrize("stage", sorted(_stages()))
def test_a_stages_code_deps_are_its_flows_import_closure(stage: str) -> None:
    entry = PROJECT / ENTRY.get(stage, f"flows/{stage}.py")
    want = {str(p.relative_to(PROJECT)) for p in closure(entry)} | DATA_DEPS.get(stage, set())
    deps = {str(d) for d in _stages()[stage].get("deps", [])}  # type: ignore[union-attr]
    have = {d for d in deps if d.split("/")[0] in PACKAGES}
    assert have == want, (
        f"dvc.yaml stage {stage}: missing {sorted(want - have)}, not imported {sorted(have - want)}"
    )


@pytest.mark.parametrize("stage", sorted(_stages()))
def test_a_stages_params_are_what_its_flow_reads(stage: str) -> None:
    entry = PROJECT / ENTRY.get(stage, f"flows/{stage}.py")
    tree = _param_tree()
    chains = {_resolve(c, tree) for c in params_chains(entry)}
    known = leaves(tree)
    want = {
        leaf
        for leaf in known
        if _under(leaf, chains)
        and not any(leaf == k or leaf.startswith(f"{k}.") for k in NOT_OUTPUT_AFFECTING)
    }
    have = {str(p) for p in _stages()[stage].get("params", [])}  # type: ignore[union-attr]
    assert have == want, (
        f"dvc.yaml stage {stage}: missing {sorted(want - have)}, not read {sorted(have - want)}"
    )
