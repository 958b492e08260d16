"""The demonstration lake: write-once object storage (directory or S3) plus a catalog of demos.

``store`` holds the storage backends (:func:`open_store`), ``catalog`` the demo metadata, push/pull
and task queries. Importing this package loads neither boto3 nor rosbags; they are imported when used.
"""

from __future__ import annotations

from hil.lake.catalog import (
    DemoFile,
    DemoQuery,
    DemoRecord,
    PullError,
    PushResult,
    Sufficiency,
    all_demos,
    calibration_key,
    check_sufficiency,
    get_json,
    get_tree,
    knowledge_key,
    list_demos,
    pull,
    pull_demo,
    push_bag,
    push_bags,
    put_json,
    put_tree,
    query_demos,
)
from hil.lake.store import (
    LakeError,
    LakeIntegrityError,
    LocalStore,
    ObjectNotFound,
    ObjectStore,
    S3Store,
    default_lake_url,
    open_store,
    store_from_params,
)

__all__ = [
    "DemoFile",
    "DemoQuery",
    "DemoRecord",
    "LakeError",
    "LakeIntegrityError",
    "LocalStore",
    "ObjectNotFound",
    "ObjectStore",
    "PullError",
    "PushResult",
    "S3Store",
    "Sufficiency",
    "all_demos",
    "calibration_key",
    "check_sufficiency",
    "default_lake_url",
    "get_json",
    "get_tree",
    "knowledge_key",
    "list_demos",
    "open_store",
    "pull",
    "pull_demo",
    "push_bag",
    "push_bags",
    "put_json",
    "put_tree",
    "query_demos",
    "store_from_params",
]
