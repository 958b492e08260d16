"""Learned knowledge in the lake: ``knowledge/<model_id>/<file>``, written manifest last.

A knowledge directory is a local directory whose ``MANIFEST.sha256`` (``sha256sum`` format: one
``<sha256>  <file>`` line per file) lists every other file in it; a saved policy is one
(:mod:`hil.skills.policy`). Its id is ``<name>-<first 16 hex of sha256(MANIFEST.sha256)>``
(:func:`knowledge_id`): the manifest names the exact bytes of every file, so the id does too.

- :func:`push_knowledge` uploads the files first and the manifest last, so the knowledge is visible
  (:func:`stored_models`) only once complete; files already stored are verified and re-uploaded
  when damaged (:func:`hil.lake.integrity.ensure_object`), a damaged manifest is rewritten, and
  different, intact knowledge under the same id is refused.
- :func:`pull_knowledge` downloads only what the stored manifest lists, verifies every sha256 and
  only then replaces the destination directory.

Nothing here knows what the files mean; only bytes, names and hashes.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from hil.io import sha256_file, staged_dir
from hil.lake.store import ObjectNotFound, ObjectStore

MANIFEST = "MANIFEST.sha256"
_PLAIN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")  # a manifest names plain files of its directory


class KnowledgeError(ValueError):
    """Stored or local knowledge that is incomplete, damaged or in conflict; the message names it."""


def parse_manifest(text: str, where: str) -> dict[str, str]:
    """``{file name: sha256}`` of a manifest's text; :class:`KnowledgeError` naming ``where`` and the
    line when malformed (a name that is not a plain file name of the directory, a bad digest)."""
    out: dict[str, str] = {}
    for i, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if len(parts) != 2 or not re.fullmatch(r"[0-9a-f]{64}", parts[0]) or not _PLAIN.match(parts[1]):
            raise KnowledgeError(f"{where}:{i}: malformed manifest line {line!r}")
        out[parts[1]] = parts[0]
    if not out:
        raise KnowledgeError(f"{where}: empty manifest")
    return out


def write_manifest(directory: Path, files: Sequence[str]) -> str:
    """Write ``directory/MANIFEST.sha256`` over ``files``; returns the manifest's own sha256."""
    lines = [f"{sha256_file(directory / f)}  {f}\n" for f in files]
    (directory / MANIFEST).write_text("".join(lines))
    return sha256_file(directory / MANIFEST)


def knowledge_id(name: str, directory: str | Path) -> str:
    """``<name in lower case>-<first 16 hex of sha256(directory/MANIFEST.sha256)>``."""
    return f"{name.lower()}-{sha256_file(Path(directory) / MANIFEST)[:16]}"


def id_matches(model_id: str, directory: Path) -> bool:
    """Whether ``directory`` holds the knowledge ``model_id`` names (its manifest hashes to the id)."""
    m = directory / MANIFEST
    return m.is_file() and model_id.rsplit("-", 1)[-1] == sha256_file(m)[:16]


@dataclass
class KnowledgePush:
    """What :func:`push_knowledge` did: every key of the knowledge, and which it wrote or repaired."""

    model_id: str
    keys: list[str]
    created: list[str] = field(default_factory=list)
    repaired: list[str] = field(default_factory=list)


def _get(store: ObjectStore, key: str) -> bytes | None:
    try:
        return bytes(store.get_bytes(key))
    except ObjectNotFound:
        return None


def is_sound(store: ObjectStore, model_id: str, manifest: bytes, required: Sequence[str] = ()) -> bool:
    """Whether stored knowledge is complete and intact: its manifest parses, lists every ``required``
    file, and every file it lists holds the bytes it says."""
    prefix = f"knowledge/{model_id}"
    try:
        listed = parse_manifest(manifest.decode("utf-8"), prefix)
    except (KnowledgeError, UnicodeDecodeError):
        return False
    if any(n not in listed for n in required):
        return False
    for name, digest in listed.items():
        data = _get(store, f"{prefix}/{name}")
        if data is None or hashlib.sha256(data).hexdigest() != digest:
            return False
    return True


def push_knowledge(
    store: ObjectStore, directory: str | Path, model_id: str, required: Sequence[str] = ()
) -> KnowledgePush:
    """Upload the knowledge directory ``directory`` to ``knowledge/<model_id>/`` (module docstring);
    ``required`` names files the manifest must list. Idempotent and repairing."""
    from hil.lake.integrity import ensure_object

    d = Path(directory)
    mkey = f"knowledge/{model_id}/{MANIFEST}"
    if not (d / MANIFEST).is_file():
        raise KnowledgeError(f"{d}: no {MANIFEST}; nothing to push")
    ours = (d / MANIFEST).read_bytes()
    listed = parse_manifest(ours.decode("utf-8"), str(d / MANIFEST))
    missing = [n for n in required if n not in listed]
    if missing:
        raise KnowledgeError(f"{d / MANIFEST}: does not list {missing}")
    stored = _get(store, mkey)
    if stored is not None and stored != ours and is_sound(store, model_id, stored, required):
        raise KnowledgeError(f"{store.url}: {mkey} already holds different bytes; pick a new model id")
    out = KnowledgePush(model_id, [f"knowledge/{model_id}/{n}" for n in (*listed, MANIFEST)])
    for name, digest in listed.items():
        key = f"knowledge/{model_id}/{name}"
        outcome = ensure_object(store, key, d / name, digest)
        if outcome != "present":
            (out.created if outcome == "created" else out.repaired).append(key)
    if stored is None:
        if store.put_bytes(mkey, ours):
            out.created.append(mkey)
        elif store.get_bytes(mkey) != ours:  # a concurrent push of other knowledge won the key
            raise KnowledgeError(f"{store.url}: {mkey} already holds different bytes; pick a new model id")
    elif stored != ours:
        store.replace_bytes(mkey, ours)
        out.repaired.append(mkey)
    return out


def pull_knowledge(store: ObjectStore, model_id: str, dest: str | Path) -> Path:
    """Download ``knowledge/<model_id>/`` into ``dest``: only the files its manifest lists, each
    verified; ``dest`` is replaced only by a complete, verified copy. Returns ``dest``."""
    prefix = f"knowledge/{model_id}"
    raw = _get(store, f"{prefix}/{MANIFEST}")
    if raw is None:
        raise KnowledgeError(
            f"{store.url}: {prefix}/ has no {MANIFEST} (no such model, or an unfinished push)"
        )
    listed = parse_manifest(raw.decode("utf-8", "replace"), f"{store.url}/{prefix}/{MANIFEST}")
    with staged_dir(Path(dest)) as tmp:
        for name, digest in listed.items():
            store.get_file(f"{prefix}/{name}", tmp / name)
            got = sha256_file(tmp / name)
            if got != digest:
                raise KnowledgeError(
                    f"{store.url}: {prefix}/{name} is corrupt: sha256 {got[:12]}... != {digest[:12]}... "
                    f"in its manifest; refusing it"
                )
        (tmp / MANIFEST).write_bytes(raw)
    return Path(dest)


def stored_models(store: ObjectStore) -> list[str]:
    """Model ids of the lake's complete knowledge: ``knowledge/<id>/`` holding a manifest."""
    suffix = f"/{MANIFEST}"
    return sorted(
        k[len("knowledge/") : -len(suffix)]
        for k in store.list("knowledge/")
        if k.endswith(suffix) and k.count("/") == 2
    )
