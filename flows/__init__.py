"""Prefect flows: one per stage, plus the pipeline, the task workflow and the deployments.

Importing this package prepares the process for Prefect (:func:`flows._common.prepare_process`):
the project's environment, one-line failure logs on the console, and a temporary API server that
survives a Ctrl-C long enough to record the interrupted runs.
"""

from flows._common import prepare_process

prepare_process()
