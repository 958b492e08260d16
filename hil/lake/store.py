"""Object stores behind the demonstration lake: one protocol, a directory store and an S3 store.

Keys are ``/``-separated relative names (``demos/<sha256>.bag``, ``calibrations/<id>.json``); they
never contain ``..``, empty segments, backslashes or a leading ``/``, so a key read from someone
else's metadata cannot escape the store's root.

Every write is *write-once*: ``put_bytes`` / ``put_file`` create the object only if the key is free
and return whether they wrote it. This is what makes concurrent uploads of content-addressed bags
safe without a lock or a shared index: the first writer wins, later writers learn "already there".

- :class:`LocalStore`: a directory (the embedded default ``data/lake``; ``file://`` URL or plain
  path). A write goes to a temporary file in the target directory and is then hard-linked into
  place, which is atomic and fails if the key exists (``os.replace`` would silently overwrite).
  No retries: a local error is not transient.
- :class:`S3Store`: ``s3://bucket/prefix`` through boto3 (AWS, MinIO or moto). Write-once is a
  conditional ``PutObject`` (``If-None-Match: *``); retries are botocore's own standard mode, per
  request (``lake.retries``), with connect and read timeouts (``lake.timeout_s``).

Write-once keys hold content-addressed bytes, so a store can tell a damaged object from a sound one:
:meth:`ObjectStore.verify` compares a stored object with the local file it must equal (size, then
the S3 ETag or the bytes), and :meth:`ObjectStore.replace_file` puts the right bytes back (the one
write that may overwrite; only :mod:`hil.lake.integrity` uses it).

A lake URL is a directory path, ``file:///abs/dir`` or ``s3://bucket/prefix``; anything else that
looks like a URL or a misspelt scheme (``s3//bucket``, ``S3://``, ``s3:bucket``, ``https://...``) is a
:class:`hil.config.ConfigError` naming it, never a local directory of that name.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable
from urllib.parse import unquote, urlparse

from hil import paths
from hil.config import ConfigError
from hil.io import sha256_file

if TYPE_CHECKING:
    from hil.config import LakeParams

TMP_PREFIX = ".hil-tmp-"
# Objects above this size go through boto3's managed (multipart, parallel) transfer, in parts of
# MULTIPART_CHUNK bytes (so the multipart ETag of a local file can be computed to verify it).
MULTIPART_THRESHOLD = 64 * 1024 * 1024
MULTIPART_CHUNK = 16 * 1024 * 1024
Verdict = Literal["ok", "missing", "damaged"]
_SEGMENT = re.compile(r"^[A-Za-z0-9._+=@,-]+$")


class LakeError(Exception):
    """Base class for lake errors; messages name the store URL and key."""


class ObjectNotFound(LakeError, FileNotFoundError):
    """The key does not exist in the store."""


class LakeIntegrityError(LakeError, ValueError):
    """An object's bytes do not match the sha256 recorded in its metadata."""


@dataclass(frozen=True)
class ObjectInfo:
    """What a listing or a HEAD says of an object: its size and, for S3, its ETag (quotes stripped)."""

    size: int
    etag: str = ""


def validate_key(key: str) -> str:
    """Return ``key`` if it is a safe relative object key, else raise ``ValueError`` naming it."""
    if not key or key.startswith("/") or "\\" in key:
        raise ValueError(f"invalid lake key {key!r}: must be a relative '/'-separated name")
    for seg in key.split("/"):
        if seg in ("", ".", "..") or not _SEGMENT.match(seg) or seg.startswith(TMP_PREFIX):
            raise ValueError(f"invalid lake key {key!r}: bad segment {seg!r}")
    return key


@runtime_checkable
class ObjectStore(Protocol):
    """A flat key -> bytes store with write-once puts."""

    @property
    def url(self) -> str:
        """Canonical URL of the store (``file:///abs/dir`` or ``s3://bucket/prefix``)."""
        ...

    def put_bytes(self, key: str, data: bytes) -> bool:
        """Create ``key`` holding ``data``; ``False`` (nothing written) if it already exists."""
        ...

    def put_file(self, key: str, path: Path) -> bool:
        """Create ``key`` from the file at ``path``; ``False`` if the key already exists."""
        ...

    def get_bytes(self, key: str) -> bytes:
        """The object's bytes; :class:`ObjectNotFound` if missing."""
        ...

    def get_file(self, key: str, dest: Path) -> Path:
        """Download ``key`` to ``dest`` (overwritten); returns ``dest``."""
        ...

    def exists(self, key: str) -> bool:
        """Whether ``key`` exists."""
        ...

    def list(self, prefix: str = "") -> list[str]:
        """All keys starting with ``prefix`` (plain string prefix, like S3), sorted."""
        ...

    def delete(self, key: str) -> None:
        """Remove ``key`` if present (used to clean up a failed push, and by tests)."""
        ...

    def head(self, key: str) -> ObjectInfo | None:
        """Size (and ETag) of ``key``; ``None`` if it does not exist."""
        ...

    def list_info(self, prefix: str = "") -> dict[str, ObjectInfo]:
        """``{key: ObjectInfo}`` for every key starting with ``prefix`` (one listing, no reads)."""
        ...

    def verify(self, key: str, local: Path, sha256: str) -> Verdict:
        """Whether ``key`` holds exactly the bytes of the local file ``local`` (whose sha256 is
        ``sha256``): ``ok``, ``missing`` or ``damaged``. Never a false ``damaged``: where a cheap
        check cannot tell, the stored bytes are read and hashed."""
        ...

    def replace_file(self, key: str, path: Path) -> None:
        """Overwrite ``key`` with the file at ``path``: only to repair a damaged content-addressed
        object with its right bytes (:mod:`hil.lake.integrity`)."""
        ...

    def replace_bytes(self, key: str, data: bytes) -> None:
        """Overwrite ``key`` with ``data`` (repair only, as :meth:`replace_file`)."""
        ...


class LocalStore:
    """A directory as an object store; keys map to files below ``root``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()

    def __repr__(self) -> str:
        return f"LocalStore({str(self.root)!r})"

    @property
    def url(self) -> str:
        return self.root.as_uri()

    def _path(self, key: str) -> Path:
        return self.root.joinpath(*validate_key(key).split("/"))

    def _write_once(self, key: str, fill: Callable[[Path], None]) -> bool:
        """Write through a temp file in the target directory, then link it into place atomically."""
        target = self._path(key)
        if target.exists():
            return False
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}"
        try:
            fill(tmp)
            try:
                os.link(tmp, target)  # atomic, and refuses to overwrite: the write-once guarantee
            except FileExistsError:
                return False
            except OSError:
                # Filesystems without hard links: check-then-replace. Only a racing writer of the same
                # key can interleave; bag keys are content hashes, so it writes identical bytes.
                if target.exists():
                    return False
                os.replace(tmp, target)
            return True
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def put_bytes(self, key: str, data: bytes) -> bool:
        def fill(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())

        return self._write_once(key, fill)

    def put_file(self, key: str, path: Path) -> bool:
        src = Path(path)
        if not src.is_file():
            raise FileNotFoundError(f"{src}: not a file, cannot store it as {key!r}")

        def fill(tmp: Path) -> None:
            # fsync before the link: metadata is written after the bag, so the bag must be durable first.
            with open(src, "rb") as fin, open(tmp, "wb") as fout:
                shutil.copyfileobj(fin, fout, 1 << 20)
                fout.flush()
                os.fsync(fout.fileno())

        return self._write_once(key, fill)

    def get_bytes(self, key: str) -> bytes:
        p = self._path(key)
        try:
            return p.read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            raise ObjectNotFound(f"{self.url}: no object {key!r}") from None

    def get_file(self, key: str, dest: Path) -> Path:
        p = self._path(key)
        if not p.is_file():
            raise ObjectNotFound(f"{self.url}: no object {key!r}")
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, dest)
        return dest

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def list(self, prefix: str = "") -> list[str]:
        # Walk only the deepest directory the prefix pins down, then filter by string prefix.
        head, _, _ = prefix.rpartition("/")
        start = self.root.joinpath(*head.split("/")) if head else self.root
        if not start.is_dir():
            return []
        base = len(str(self.root)) + 1
        out: list[str] = []
        stack = [str(start)]
        while stack:
            with os.scandir(stack.pop()) as it:
                for e in it:
                    if e.name.startswith(TMP_PREFIX):
                        continue
                    if e.is_dir(follow_symlinks=False):
                        stack.append(e.path)
                    elif e.is_file(follow_symlinks=False):
                        key = e.path[base:].replace(os.sep, "/")
                        if key.startswith(prefix):
                            out.append(key)
        return sorted(out)

    def delete(self, key: str) -> None:
        p = self._path(key)
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
        # Drop directories the delete emptied (ROS2 bag folders), never the root.
        parent = p.parent
        while parent != self.root and parent.is_dir():
            try:
                parent.rmdir()
            except OSError:
                break
            parent = parent.parent

    def head(self, key: str) -> ObjectInfo | None:
        p = self._path(key)
        try:
            st = p.stat()
        except (FileNotFoundError, NotADirectoryError):
            return None
        return ObjectInfo(st.st_size) if p.is_file() else None

    def list_info(self, prefix: str = "") -> dict[str, ObjectInfo]:
        out = {}
        for key in self.list(prefix):
            info = self.head(key)
            if info is not None:
                out[key] = info
        return out

    def verify(self, key: str, local: Path, sha256: str) -> Verdict:
        p = self._path(key)
        if not p.is_file():
            return "missing"
        if p.stat().st_size != Path(local).stat().st_size:
            return "damaged"
        return "ok" if sha256_file(p) == sha256 else "damaged"

    def _replace(self, key: str, fill: Callable[[Path], None]) -> None:
        target = self._path(key)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f"{TMP_PREFIX}{uuid.uuid4().hex}"
        try:
            fill(tmp)
            os.replace(tmp, target)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def replace_file(self, key: str, path: Path) -> None:
        src = Path(path)

        def fill(tmp: Path) -> None:
            with open(src, "rb") as fin, open(tmp, "wb") as fout:
                shutil.copyfileobj(fin, fout, 1 << 20)
                fout.flush()
                os.fsync(fout.fileno())

        self._replace(key, fill)

    def replace_bytes(self, key: str, data: bytes) -> None:
        def fill(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())

        self._replace(key, fill)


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
        if src.stat().st_size <= MULTIPART_THRESHOLD:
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
            if int(resp.get("ContentLength", 0)) > MULTIPART_THRESHOLD:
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
        if src.stat().st_size > MULTIPART_THRESHOLD:
            self._upload(key, src)
            return
        with open(src, "rb") as f:
            self._call("put", key, self.client.put_object, Bucket=self.bucket, Key=self._key(key), Body=f)

    def replace_bytes(self, key: str, data: bytes) -> None:
        self._call("put", key, self.client.put_object, Bucket=self.bucket, Key=self._key(key), Body=data)

    def _upload(self, key: str, src: Path) -> None:
        from boto3.s3.transfer import TransferConfig

        cfg = TransferConfig(multipart_threshold=MULTIPART_THRESHOLD, multipart_chunksize=MULTIPART_CHUNK)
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


def local_etag(path: Path, like: str) -> str | None:
    """The S3 ETag an upload of ``path`` would get, in the form of ``like``: the MD5 for a single
    PUT, or the MD5 of the parts' MD5s plus ``-<parts>`` for a multipart upload in parts of
    :data:`MULTIPART_CHUNK`. ``None`` when ``like`` has a part count this chunking cannot give."""
    if "-" not in like:
        h = hashlib.md5(usedforsecurity=False)
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
        return h.hexdigest()
    parts = like.rsplit("-", 1)[1]
    digests = []
    with open(path, "rb") as f:
        while chunk := f.read(MULTIPART_CHUNK):
            digests.append(hashlib.md5(chunk, usedforsecurity=False).digest())
    if not parts.isdigit() or int(parts) != len(digests):
        return None
    return f"{hashlib.md5(b''.join(digests), usedforsecurity=False).hexdigest()}-{len(digests)}"


_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):")
_SCHEME_TYPO = re.compile(
    r"^(s3|s3a|s3n|file|https?|gs|gcs|az|abfss?|wasbs?|minio|ftp)(:|/|$)", re.IGNORECASE
)
_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$")


def check_lake_url(url: str) -> str:
    """Return ``url`` if it is a directory path, ``file:///abs/dir`` or ``s3://bucket[/prefix]``;
    else :class:`hil.config.ConfigError` saying what is wrong (misspelt schemes are never taken for
    directory names)."""
    hint = "a lake is a directory path or s3://bucket/prefix"
    if not url or not url.strip():
        raise ConfigError(f"lake URL is empty; {hint}")
    if "://" in url:
        scheme, _, rest = url.partition("://")
        if scheme == "s3":
            bucket = rest.split("/", 1)[0]
            if not bucket:
                raise ConfigError(f"lake URL {url!r}: an S3 lake URL needs a bucket: s3://bucket[/prefix]")
            if not _BUCKET.match(bucket):
                raise ConfigError(f"lake URL {url!r}: {bucket!r} is not an S3 bucket name; {hint}")
            return url
        if scheme == "file":
            return url
        if scheme.lower() in ("s3", "file"):
            raise ConfigError(f"lake URL {url!r}: the scheme is written {scheme.lower()}://, in lower case")
        if scheme.lower() in ("http", "https"):
            raise ConfigError(
                f"lake URL {url!r}: an S3-compatible server is given by AWS_ENDPOINT_URL or lake.endpoint_url, "
                f"the lake by s3://bucket/prefix"
            )
        raise ConfigError(f"lake URL {url!r}: unsupported scheme {scheme!r}; {hint}")
    m = _SCHEME.match(url)
    if (m and len(m.group(1)) > 1) or _SCHEME_TYPO.match(url):
        raise ConfigError(
            f"lake URL {url!r} looks like a URL with a misspelt scheme; {hint} (e.g. s3://bucket/hil)"
        )
    return url


def default_lake_url(configured: str | None = None) -> str:
    """``$HIL_LAKE_URL`` if set, else ``configured`` (params ``lake.url``), else ``data/lake``."""
    return os.environ.get("HIL_LAKE_URL") or configured or str(paths.lake_dir())


def open_store(
    url: str | None = None,
    endpoint_url: str | None = None,
    retries: int = 3,
    cache_dir: str | Path | None = None,
    timeout_s: float = 20.0,
) -> ObjectStore:
    """Open the lake at ``url``: ``s3://bucket/prefix``, ``file:///dir`` or a plain directory path.

    ``url`` defaults to ``$HIL_LAKE_URL`` or the embedded ``data/lake``; relative paths are resolved
    against the project root (:func:`hil.paths.root`). ``endpoint_url``, ``retries`` and
    ``cache_dir`` (local metadata cache; one subdirectory per lake URL) only matter for S3.
    """
    url = check_lake_url(url or default_lake_url())
    parsed = urlparse(url)
    if parsed.scheme == "s3":
        cache = None
        if cache_dir is not None:
            tag = hashlib.sha256(f"{endpoint_url or ''} {url.rstrip('/')}".encode()).hexdigest()[:16]
            cache = Path(cache_dir) / tag
        return S3Store(
            parsed.netloc,
            parsed.path,
            endpoint_url=endpoint_url,
            retries=retries,
            cache_dir=cache,
            timeout_s=timeout_s,
        )
    if parsed.scheme == "file":
        if parsed.netloc not in ("", "localhost"):
            raise ConfigError(f"lake URL {url!r}: file:// URLs must be local (file:///abs/path)")
        root = Path(unquote(parsed.path))
    else:
        p = Path(url).expanduser()
        root = p if p.is_absolute() else paths.root() / p
    if root.exists() and not root.is_dir():
        raise ConfigError(f"lake URL {url!r}: {root} is a file, not a directory")
    return LocalStore(root)


def store_from_params(lake: LakeParams, url: str | None = None) -> ObjectStore:
    """Open the lake a command should use: ``url`` (e.g. ``--lake``) > ``$HIL_LAKE_URL`` > ``lake.url``.

    The S3 endpoint is ``$AWS_ENDPOINT_URL`` if set, else ``lake.endpoint_url`` (``None``: AWS itself).
    """
    endpoint = os.environ.get("AWS_ENDPOINT_URL") or lake.endpoint_url
    cache = None
    if lake.cache_dir is not None:
        cache = Path(lake.cache_dir).expanduser()
        cache = cache if cache.is_absolute() else paths.root() / cache
    return open_store(
        url or default_lake_url(lake.url),
        endpoint_url=endpoint,
        retries=lake.retries,
        cache_dir=cache,
        timeout_s=lake.timeout_s,
    )
