"""The HTML report: Table 1-3 style summaries beside the paper's numbers, plots, failed trials.

:func:`write_report` reads only stage outputs (JSON, CSV, parquet, saved policies; where from:
:class:`ReportInputs`), draws PNGs with matplotlib (and copies the pybullet key frames the execute
stage rendered), replays and films a trial of each task (``replay/``, ``video/``), and writes
``reports/index.html``, readable with no server.

- ``inputs.py``: :class:`ReportInputs` and the readers of the stage outputs.
- ``tables.py``: the tables' headers and rows (Table 1 / 2 / 3, model comparison, per primitive)
  and the cell formatting; the paper's numbers come from :mod:`hil.paper`.
- ``plots.py``: the figures (error curves, calibration residuals, demos vs learned, rollout timeline).
- ``rollout.py``: which evaluated task a policy's rollout is shown at, and that rollout.
- ``trials.py``: failed trials and their key frames.
- ``replay.py``: a trial in 3-D, one offline HTML page of meshcat's viewer (also ``hil view``).
- ``video.py``: a trial on video, its joints replayed in the pybullet scene, H.264 MP4.
- ``media.py``: which trials of each task the report replays and films.
- ``page.py``: :func:`write_report`, one function per section of the page.
"""

from hil.report.inputs import ReportInputs
from hil.report.page import write_report
from hil.report.plots import (
    plot_calibration,
    plot_demos_vs_learned,
    plot_error_curves,
    plot_rollout_timeline,
)
from hil.report.rollout import read_rollout
from hil.report.tables import (
    comparison_rows,
    primitive_rows,
    table2_header,
    table2_rows,
    table3_rows,
)
from hil.report.trials import failed_trials, failed_trials_html

__all__ = [
    "ReportInputs",
    "comparison_rows",
    "failed_trials",
    "failed_trials_html",
    "plot_calibration",
    "plot_demos_vs_learned",
    "plot_error_curves",
    "plot_rollout_timeline",
    "primitive_rows",
    "read_rollout",
    "table2_header",
    "table2_rows",
    "table3_rows",
    "write_report",
]
