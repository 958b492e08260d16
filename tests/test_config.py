"""params.yaml is validated once, fails with the field and the value, and DVC sees every param."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from hil.config import ConfigError, load_params, parse_overrides

PROJECT = Path(__file__).resolve().parents[1]
# Keys that change how a stage runs, not what it produces (so no stage needs to re-run for them).
NOT_OUTPUT_AFFECTING = {
    "lake.retries",
    "lake.timeout_s",
    "lake.workers",
    "lake.cache_dir",
    "runtime.task_runner",
    "runtime.workers",
    "runtime.dask_address",
    "lake.min_demos",
    "lake.near_radius_m",
    # `hil task` only (no DVC stage runs a single task)
    "task.min_success_probability",
    "task.abstain_request",
}
# Values that are mappings but are one parameter each.
MAPPING_LEAVES = {"assemble.datasets", "execute.locations", "demos.calibration.locations"}


def leaves(d: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key not in MAPPING_LEAVES:
            out += leaves(v, key + ".")
        else:
            out.append(key)
    return out


def test_the_project_params_validate() -> None:
    p = load_params(PROJECT / "params.yaml")
    assert p.train.epochs == 500 and set(p.assemble.datasets) >= {"D1", "D2", "D3"}


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("train.epochs=-3", "train.epochs"),
        ("train.epochz=3", "train.epochz: Extra inputs are not permitted"),
        ("execute.tile=3x3", "execute.tile: Input should be '1x1' or '2x2' (got '3x3')"),
        ("train.datasets=[D9]", "undeclared datasets ['D9']"),
        ("assemble.datasets.X={sets: [nope]}", "unknown demo sets ['nope']"),
    ],
)
def test_bad_values_name_the_field_and_the_value(override: str, message: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_params(PROJECT / "params.yaml", [override])
    assert message in str(e.value)


def test_overrides_parse_as_yaml_and_nest() -> None:
    assert parse_overrides(["train.epochs=100", "execute.locations.new=[3.5, 1.5, 2.0]"]) == {
        "train": {"epochs": 100},
        "execute": {"locations": {"new": [3.5, 1.5, 2.0]}},
    }
    with pytest.raises(ConfigError, match=r"section\.key=value"):
        parse_overrides(["train.epochs"])


def test_dvc_stages_declare_every_param_as_a_leaf_key() -> None:
    params = yaml.safe_load((PROJECT / "params.yaml").read_text())
    declared: set[str] = set()
    for stage in yaml.safe_load((PROJECT / "dvc.yaml").read_text())["stages"].values():
        for p in stage.get("params", []):
            assert isinstance(p, str)
            declared.add(p)
    known = set(leaves(params))
    assert declared <= known, f"dvc.yaml declares params that params.yaml lacks: {sorted(declared - known)}"
    missing = known - declared - NOT_OUTPUT_AFFECTING
    assert not missing, f"params no DVC stage depends on: {sorted(missing)}"
