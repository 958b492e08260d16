"""The demonstration lake: write-once object storage (directory or S3) plus a catalog of demos.

- ``store``: the object-store protocol, keys, errors and lake URLs (:func:`open_store`).
- ``local`` / ``s3``: the storage backends (:class:`LocalStore`, :class:`S3Store`).
- ``records``: what the lake stores about a demo (:class:`DemoRecord`) and the filters over them.
- ``push`` / ``pull``: bags in and out, verified and repaired.
- ``catalog``: listing, task queries, sufficiency, JSON helpers.
- ``index``: the catalog index (Parquet under ``catalog/``) that listing and queries read.
- ``knowledge``: a model's files under ``knowledge/<id>/``, manifest last.
- ``integrity``: the deep check and repair.

Importing this package loads neither boto3, pyarrow nor rosbags; they are imported when used.
"""

from __future__ import annotations

from hil.lake import index
from hil.lake.catalog import (
    Sufficiency,
    all_demos,
    calibration_key,
    check_sufficiency,
    get_json,
    get_tree,
    json_records,
    knowledge_key,
    list_demos,
    put_json,
    put_tree,
    query_demos,
)
from hil.lake.local import LocalStore
from hil.lake.pull import PullError, pull, pull_demo
from hil.lake.push import PushResult, push_bag, push_bags
from hil.lake.records import DemoFile, DemoQuery, DemoRecord
from hil.lake.s3 import S3Store
from hil.lake.store import (
    LakeError,
    LakeIntegrityError,
    ObjectNotFound,
    ObjectStore,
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
    "index",
    "json_records",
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
