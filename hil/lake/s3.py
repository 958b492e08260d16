"""An S3 bucket as a lake object store (:class:`S3Store`): ``s3://bucket/prefix`` through boto3.

Works with AWS, MinIO or moto. Write-once is a conditional ``PutObject`` (``If-None-Match: *``);
retries are botocore's own standard mode, per request (``lake.retries``), with connect and read
timeouts (``lake.timeout_s``). boto3 and botocore are imported only when a store is built or used,
so importing :mod:`hil.lake` does not load them.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hil.config import ConfigError
from hil.lake import store as _store
from hil.lake.store import (
    TMP_PREFIX,
    LakeError,
    ObjectInfo,
    ObjectNotFound,
    Verdict,
    local_etag,
    validate_key,
)

# The multipart constants are read from hil.lake.store at call time (``_store.MULTIPART_*``), so an
# upload and local_etag always agree on the part size, even where the constants are changed (tests).


def _client_error_code(err: Exception) -> str:
    resp = getattr(err, "response", None) or {}
    return str(resp.get("Error", {}).get("Code", ""))


class S3Store:
    """``s3://bucket/prefix`` through boto3; keys live under ``prefix/``.

    ``endpoint_url`` selects a non-AWS server (MinIO, moto); ``None`` lets botocore resolve it
    (``AWS_ENDPOINT_URL`` / ``AWS_ENDPOINT_URL_S3`` or AWS itself). ``retries`` is the number of
    retries after the first attempt (botocore standard mode, with its backoff and throttling rules).
    ``cache_dir``, if given, keeps local copies of objects read through :meth:`get_cached`, keyed by
    key + ETag: lake objects are write-once, so a copy stays valid until the object's ETag changes.
    """

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        endpoint_url: str | None = None,
        retries: int = 3,
        max_pool_connections: int = 16,
        client: Any | None = None,
        cache_dir: str | Path | None = None,
        timeout_s: float = 20.0,
    ) -> None:
        if not bucket:
            raise ConfigError("S3 lake URL needs a bucket: s3://bucket[/prefix]")
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.endpoint_url = endpoint_url
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        if client is None:
            import boto3
            from botocore.config import Config

            cfg = Config(
                retries={"total_max_attempts": retries + 1, "mode": "standard"},
                max_pool_connections=max_pool_connections,
                connect_timeout=timeout_s,
                read_timeout=timeout_s,
            )
            client = boto3.session.Session().client("s3", endpoint_url=endpoint_url, config=cfg)
        self.client = client

    def __repr__(self) -> str:
        return f"S3Store({self.url!r}, endpoint_url={self.endpoint_url!r})"

    @property
    def url(self) -> str:
        return f"s3://{self.bucket}/{self.prefix}" if self.prefix else f"s3://{self.bucket}"

    def _key(self, key: str) -> str:
        validate_key(key)
        return f"{self.prefix}/{key}" if self.prefix else key

    @contextlib.contextmanager
    def _translate(self, what: str, key: str) -> Iterator[None]:
        """Credential and connection failures -> :class:`LakeError` naming the lake and the key.

        ``ClientError`` (an S3 answer such as 404 or 412) passes through for the caller to interpret.
        """
        from botocore.exceptions import BotoCoreError, NoCredentialsError

        try:
            yield
        except NoCredentialsError:
            raise LakeError(
                f"{self.url}: no AWS credentials (set AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY or a profile)"
            ) from None
        except BotoCoreError as e:
            from hil.env import redact

            raise LakeError(f"{self.url}: {what} {key!r} failed: {redact(str(e))}") from e

    def _call(self, what: str, key: str, fn: Any, **kw: Any) -> Any:
        """Run one boto3 call under :meth:`_translate`."""
        with self._translate(what, key):
            return fn(**kw)

    def _put(self, key: str, body: Any) -> bool:
        from botocore.exceptions import ClientError

        try:
            self._call(
                "put",
                key,
                self.client.put_object,
                Bucket=self.bucket,
                Key=self._key(key),
                Body=body,
                IfNoneMatch="*",
            )
        except ClientError as e:
            # 412: the key exists; 409: a concurrent conditional write to the same key is in flight.
            if _client_error_code(e) in ("PreconditionFailed", "412", "ConditionalRequestConflict", "409"):
                return False
            raise LakeError(f"{self.url}: put {key!r} failed: {e}") from e
        return True

    def put_bytes(self, key: str, data: bytes) -> bool:
        return self._put(key, data)

    def put_file(self, key: str, path: Path) -> bool:
        src = Path(path)
        if not src.is_file():
            raise FileNotFoundError(f"{src}: not a file, cannot store it as {key!r}")
        if src.stat().st_size <= _store.MULTIPART_THRESHOLD:
            with open(src, "rb") as f:
                return self._put(key, f)
        # boto3's managed transfer cannot send If-None-Match; keys are content hashes, so a racing
        # writer uploads the very same bytes and the check-then-upload race is harmless.
        if self.exists(key):
            return False
        self._upload(key, src)
        return True

    def get_bytes(self, key: str) -> bytes:
        from botocore.exceptions import ClientError

        try:
            resp = self._call("get", key, self.client.get_object, Bucket=self.bucket, Key=self._key(key))
        except ClientError as e:
            if _client_error_code(e) in ("NoSuchKey", "404"):
                raise ObjectNotFound(f"{self.url}: no object {key!r}") from None
            raise LakeError(f"{self.url}: get {key!r} failed: {e}") from e
        return bytes(resp["Body"].read())

    def get_file(self, key: str, dest: Path) -> Path:
        from botocore.exceptions import ClientError

        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            resp = self._call("get", key, self.client.get_object, Bucket=self.bucket, Key=self._key(key))
            body = resp["Body"]
            if int(resp.get("ContentLength", 0)) > _store.MULTIPART_THRESHOLD:
                # Large objects: boto3's managed transfer fetches byte ranges in parallel.
                body.close()
                self._call(
                    "download",
                    key,
                    self.client.download_file,
                    Bucket=self.bucket,
                    Key=self._key(key),
                    Filename=str(dest),
                )
                return dest
            # Small objects: one streamed GET; the managed transfer's thread pool costs more than it saves.
            with self._translate("download", key), open(dest, "wb") as f:
                for chunk in body.iter_chunks(1 << 20):
                    f.write(chunk)
        except ClientError as e:
            if _client_error_code(e) in ("NoSuchKey", "404"):
                raise ObjectNotFound(f"{self.url}: no object {key!r}") from None
            raise LakeError(f"{self.url}: download {key!r} failed: {e}") from e
        return dest

    def exists(self, key: str) -> bool:
        from botocore.exceptions import ClientError

        try:
            self._call("head", key, self.client.head_object, Bucket=self.bucket, Key=self._key(key))
        except ClientError as e:
            if _client_error_code(e) in ("NoSuchKey", "404", "NotFound"):
                return False
            raise LakeError(f"{self.url}: head {key!r} failed: {e}") from e
        return True

    def list(self, prefix: str = "") -> list[str]:
        from botocore.exceptions import ClientError

        full = f"{self.prefix}/{prefix}" if self.prefix else prefix
        strip = len(self.prefix) + 1 if self.prefix else 0
        out: list[str] = []
        try:
            with self._translate("list", prefix):
                pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full)
                for page in pages:
                    out.extend(obj["Key"][strip:] for obj in page.get("Contents", []))
        except ClientError as e:
            raise LakeError(f"{self.url}: list {prefix!r} failed: {e}") from e
        return sorted(out)

    def list_info(self, prefix: str = "") -> dict[str, ObjectInfo]:
        """``{key: ObjectInfo(size, ETag)}`` for all keys starting with ``prefix`` (one paginated
        listing, no GETs)."""
        from botocore.exceptions import ClientError

        full = f"{self.prefix}/{prefix}" if self.prefix else prefix
        strip = len(self.prefix) + 1 if self.prefix else 0
        out: dict[str, ObjectInfo] = {}
        try:
            with self._translate("list", prefix):
                pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full)
                for page in pages:
                    out.update(
                        (
                            o["Key"][strip:],
                            ObjectInfo(int(o.get("Size", 0)), str(o.get("ETag", "")).strip('"')),
                        )
                        for o in page.get("Contents", [])
                    )
        except ClientError as e:
            raise LakeError(f"{self.url}: list {prefix!r} failed: {e}") from e
        return out

    def head(self, key: str) -> ObjectInfo | None:
        from botocore.exceptions import ClientError

        try:
            r = self._call("head", key, self.client.head_object, Bucket=self.bucket, Key=self._key(key))
        except ClientError as e:
            if _client_error_code(e) in ("NoSuchKey", "404", "NotFound"):
                return None
            raise LakeError(f"{self.url}: head {key!r} failed: {e}") from e
        return ObjectInfo(int(r.get("ContentLength", 0)), str(r.get("ETag", "")).strip('"'))

    def verify(self, key: str, local: Path, sha256: str) -> Verdict:
        info = self.head(key)
        if info is None:
            return "missing"
        if info.size != Path(local).stat().st_size:
            return "damaged"
        if info.etag and local_etag(Path(local), info.etag) == info.etag:
            return "ok"
        # The ETag cannot tell (another part size, server-side encryption): compare the bytes.
        try:
            data = self.get_bytes(key)
        except ObjectNotFound:
            return "missing"
        return "ok" if hashlib.sha256(data).hexdigest() == sha256 else "damaged"

    def replace_file(self, key: str, path: Path) -> None:
        src = Path(path)
        if src.stat().st_size > _store.MULTIPART_THRESHOLD:
            self._upload(key, src)
            return
        with open(src, "rb") as f:
            self._call("put", key, self.client.put_object, Bucket=self.bucket, Key=self._key(key), Body=f)

    def replace_bytes(self, key: str, data: bytes) -> None:
        self._call("put", key, self.client.put_object, Bucket=self.bucket, Key=self._key(key), Body=data)

    def _upload(self, key: str, src: Path) -> None:
        from boto3.s3.transfer import TransferConfig

        cfg = TransferConfig(
            multipart_threshold=_store.MULTIPART_THRESHOLD, multipart_chunksize=_store.MULTIPART_CHUNK
        )
        self._call(
            "upload",
            key,
            self.client.upload_file,
            Filename=str(src),
            Bucket=self.bucket,
            Key=self._key(key),
            Config=cfg,
        )

    def _cache_path(self, key: str, etag: str) -> Path | None:
        if self.cache_dir is None or not re.fullmatch(r"[0-9A-Za-z-]+", etag):
            return None
        return self.cache_dir.joinpath(*validate_key(key).split("/")).with_name(
            f"{key.rsplit('/', 1)[-1]}.{etag}"
        )

    def get_cached(self, key: str, etag: str) -> bytes:
        """The object's bytes, from the local cache when a copy with this ``etag`` exists."""
        cp = self._cache_path(key, etag)
        if cp is not None and cp.is_file():
            return cp.read_bytes()
        data = self.get_bytes(key)
        if cp is not None:
            # A cache that cannot be written only costs speed; never fail a read for it.
            with contextlib.suppress(OSError):
                cp.parent.mkdir(parents=True, exist_ok=True)
                tmp = cp.with_name(f"{TMP_PREFIX}{uuid.uuid4().hex}")
                tmp.write_bytes(data)
                os.replace(tmp, cp)
        return data

    def delete(self, key: str) -> None:
        self._call("delete", key, self.client.delete_object, Bucket=self.bucket, Key=self._key(key))
