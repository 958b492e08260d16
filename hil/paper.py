"""The paper's published numbers (Yu, Kamat & Menassa), one source for every side-by-side table.

Units: the ``*_M`` figures are metres; Table 2's ``error_mean`` / ``error_var`` / ``time_mean`` are
the published values in the paper's own units (the report shows them as printed); success rates are
fractions in [0, 1]. Datasets are ``D1``-``D3``, locations ``original`` / ``new`` (the keys of
``execute.locations``). Source: reference/PAPER-NOTES.md.
"""

from __future__ import annotations

# Table 2: per dataset, the demonstrations and the learned skill's error and duration.
PAPER_TABLE2: dict[str, dict[str, float]] = {
    "D1": {"demos": 5, "error_mean": 0.389, "error_var": 0.454, "time_mean": 19.356},
    "D2": {"demos": 10, "error_mean": 0.184, "error_var": 0.183, "time_mean": 19.264},
    "D3": {"demos": 15, "error_mean": 0.0639, "error_var": 0.00885, "time_mean": 19.115},
}
PAPER_VAE_ERROR_M = 0.000895  # the VAE's reconstruction error after 500 epochs
PAPER_CALIBRATION_ERROR_M = 0.0019  # the mean DTEC -> world calibration error
# Table 3: success rate at the original and the new location, over PAPER_TRIALS trials per cell.
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "D1": {"original": 0.8, "new": 0.0},
    "D3": {"original": 1.0, "new": 0.8},
}
PAPER_TRIALS = 5
