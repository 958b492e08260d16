"""Object stores behind the demonstration lake: the protocol, keys, errors and lake URLs.

Keys are ``/``-separated relative names (``demos/<sha256>.bag``, ``calibrations/<id>.json``); they
never contain ``..``, empty segments, backslashes or a leading ``/``, so a key read from someone
else's metadata cannot escape the store's root.

Every write is *write-once*: ``put_bytes`` / ``put_file`` create the object only if the key is free
and return whether they wrote it. This is what makes concurrent uploads of content-addressed bags
safe without a lock or a shared index: the first writer wins, later writers learn "already there".

- :class:`hil.lake.local.LocalStore`: a directory (the embedded default ``data/lake``; ``file://``
  URL or plain path); atomic write-once through a hard link, no retries.
- :class:`hil.lake.s3.S3Store`: ``s3://bucket/prefix`` through boto3 (AWS, MinIO or moto);
  conditional ``PutObject``, botocore's standard retries. boto3 is imported only when one is used.

Write-once keys hold content-addressed bytes, so a store can tell a damaged object from a sound one:
:meth:`ObjectStore.verify` compares a stored object with the local file it must equal (size, then
the S3 ETag or the bytes), and :meth:`ObjectStore.replace_file` puts the right bytes back (the one
write that may overwrite; only :mod:`hil.lake.integrity` uses it).

A lake URL is a directory path, ``file:///abs/dir`` or ``s3://bucket/prefix``; anything else that
looks like a URL or a misspelt scheme (``s3//bucket``, ``S3://``, ``s3:bucket``, ``https://...``) is a
:class:`hil.config.ConfigError` naming it, never a local directory of that name.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable
from urllib.parse import unquote, urlparse

from hil import paths
from hil.config import ConfigError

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
    # The backends import this module's protocol and errors, so they are imported here, when used.
    from hil.lake.local import LocalStore
    from hil.lake.s3 import S3Store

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
