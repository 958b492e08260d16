"""Lake integrity: verified writes that repair what they find damaged, a deep check, and repair.

Lake objects are write-once, so a damaged object (a bag overwritten with other bytes, a metadata JSON
that no longer parses, a file missing from a model's knowledge) would otherwise stay damaged for
good. Three tools fix that:

- :func:`ensure_object` is how every multi-object writer (demo push, knowledge push) puts a file: it
  creates the object if the key is free, else verifies the stored bytes against the local file
  (size and checksum, :meth:`ObjectStore.verify`) and re-uploads them when they differ. Keys are
  content-addressed, so the local file *is* what the key must hold.
- :func:`deep_check` reads every object of the lake: each demo's metadata, every file it lists
  (size and sha256 of the stored bytes), objects no valid record lists, each knowledge directory's
  manifest and files, each calibration, and the catalog index against the valid metadata (a demo
  the index lacks or lists wrongly, an unreadable index file). It changes nothing and reports
  what it found.
- :func:`repair` runs the check, finds local copies of what is damaged (bags by their content hash,
  policy directories by their model id) under the given paths and re-pushes them through the
  repairing writers, and rebuilds the index from the metadata when it is off. What no local copy
  can fix is reported, never guessed.

Multi-object writes become visible only when complete: a demo is listed once its metadata JSON
(written last) exists, a model once its ``MANIFEST.sha256`` (written last) does; readers trust only
what those name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import re
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hil.io import sha256_file
from hil.lake.knowledge import MANIFEST, KnowledgeError, id_matches, parse_manifest, push_knowledge
from hil.lake.store import ObjectInfo, ObjectNotFound, ObjectStore

log = logging.getLogger(__name__)

Outcome = Literal["created", "present", "repaired"]
_META = re.compile(r"^demos/([0-9a-f]{64})\.json$")
_KNOWLEDGE = re.compile(r"^knowledge/([^/]+)/(.+)$")


def ensure_object(store: ObjectStore, key: str, local: Path, sha256: str | None = None) -> Outcome:
    """Make ``key`` hold exactly the bytes of ``local``: ``created`` (the key was free), ``present``
    (it already held them) or ``repaired`` (it held other bytes, or vanished, and was re-uploaded).

    Only for content-addressed keys, whose right bytes are known: a key that holds other bytes is
    damaged by definition."""
    local = Path(local)
    if store.put_file(key, local):
        return "created"
    state = store.verify(key, local, sha256 or sha256_file(local))
    if state == "ok":
        return "present"
    log.warning("lake %s: %s is %s; uploading it again from %s", store.url, key, state, local)
    store.replace_file(key, local)
    return "repaired"


# ------------------------------------------------------------------------------------- deep check


@dataclass(frozen=True)
class Finding:
    """One problem :func:`deep_check` found: the key, what is wrong, and which demo or model it
    belongs to (``owner``: ``demo:<id>``, ``model:<id>``, ``calibration:<id>`` or ``""``)."""

    key: str
    problem: str  # damaged | missing | invalid-metadata | orphan | incomplete | invalid | index
    detail: str
    owner: str = ""

    def line(self) -> str:
        """One line for the command's output."""
        return f"{self.problem}: {self.key}: {self.detail}"


@dataclass
class CheckReport:
    """What :func:`deep_check` verified (``checked``: objects read and found sound) and found."""

    url: str
    checked: int = 0
    demos: int = 0
    models: int = 0
    calibrations: int = 0
    findings: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No finding."""
        return not self.findings

    def to_json(self) -> dict[str, Any]:
        """Counts and findings, for ``--json``."""
        return {
            "lake": self.url,
            "ok": self.ok,
            "objects_verified": self.checked,
            "demos": self.demos,
            "models": self.models,
            "calibrations": self.calibrations,
            "findings": [f.__dict__ for f in self.findings],
        }


def _remote_sha(store: ObjectStore, key: str) -> str | None:
    try:
        return hashlib.sha256(store.get_bytes(key)).hexdigest()
    except ObjectNotFound:
        return None


def _check_demos(
    store: ObjectStore,
    listing: dict[str, ObjectInfo],
    report: CheckReport,
    pool: ThreadPoolExecutor,
    valid: set[str],
) -> set[str]:
    """Verify every demo record and the files it lists; returns the keys the valid records own and
    adds the valid records' demo ids to ``valid``."""
    from hil.lake.records import DemoRecord

    owned: set[str] = set()
    to_hash: list[tuple[str, str, str]] = []  # key, expected sha256, owner
    for key in sorted(k for k in listing if _META.match(k)):
        demo_id = _META.match(key).group(1)  # type: ignore[union-attr]
        owner = f"demo:{demo_id}"
        owned.add(key)
        try:
            rec = DemoRecord.from_json(json.loads(store.get_bytes(key)), key)
            if rec.demo_id != demo_id:
                raise ValueError(f"it describes demo {rec.demo_id}")
        except (ValueError, ObjectNotFound) as e:
            report.findings.append(Finding(key, "invalid-metadata", str(e), owner))
            continue
        report.demos += 1
        report.checked += 1
        valid.add(demo_id)
        for f in rec.files:
            owned.add(f.key)
            info = listing.get(f.key)
            if info is None:
                report.findings.append(Finding(f.key, "missing", f"listed by {key}, not stored", owner))
            elif info.size != f.size:
                report.findings.append(
                    Finding(f.key, "damaged", f"{info.size} bytes stored, {f.size} recorded in {key}", owner)
                )
            else:
                to_hash.append((f.key, f.sha256, owner))
    for (key, want, owner), got in zip(
        to_hash, pool.map(lambda t: _remote_sha(store, t[0]), to_hash), strict=True
    ):
        if got is None:
            report.findings.append(Finding(key, "missing", "vanished while checking", owner))
        elif got != want:
            report.findings.append(
                Finding(
                    key, "damaged", f"sha256 {got[:12]}... != {want[:12]}... recorded in its metadata", owner
                )
            )
        else:
            report.checked += 1
    return owned


def _check_knowledge(
    store: ObjectStore, listing: dict[str, ObjectInfo], report: CheckReport, pool: ThreadPoolExecutor
) -> set[str]:
    models: dict[str, set[str]] = {}
    for key in listing:
        m = _KNOWLEDGE.match(key)
        if m:
            models.setdefault(m.group(1), set()).add(m.group(2))
    owned: set[str] = set()
    for mid, names in sorted(models.items()):
        owner = f"model:{mid}"
        mkey = f"knowledge/{mid}/{MANIFEST}"
        if MANIFEST not in names:
            report.findings.append(
                Finding(
                    f"knowledge/{mid}/",
                    "incomplete",
                    f"no {MANIFEST} (an unfinished push; not visible)",
                    owner,
                )
            )
            continue
        owned.update(f"knowledge/{mid}/{n}" for n in names)
        try:
            listed = parse_manifest(store.get_bytes(mkey).decode("utf-8", "replace"), mkey)
        except (KnowledgeError, ObjectNotFound) as e:
            report.findings.append(Finding(mkey, "invalid", str(e), owner))
            continue
        report.models += 1
        keys = [f"knowledge/{mid}/{n}" for n in listed]
        for n in sorted(names - set(listed) - {MANIFEST}):
            report.findings.append(Finding(f"knowledge/{mid}/{n}", "orphan", f"not listed in {mkey}", owner))
        for key, want, got in zip(
            keys, listed.values(), pool.map(lambda k: _remote_sha(store, k), keys), strict=True
        ):
            if got is None:
                report.findings.append(Finding(key, "missing", f"listed in {mkey}, not stored", owner))
            elif got != want:
                report.findings.append(
                    Finding(key, "damaged", f"sha256 {got[:12]}... != {want[:12]}... in {mkey}", owner)
                )
            else:
                report.checked += 1
        report.checked += 1
    return owned


def _check_calibrations(store: ObjectStore, listing: dict[str, ObjectInfo], report: CheckReport) -> set[str]:
    owned = set()
    for key in sorted(k for k in listing if k.startswith("calibrations/") and k.endswith(".json")):
        owned.add(key)
        cid = key[len("calibrations/") : -len(".json")]
        try:
            doc = json.loads(store.get_bytes(key))
            if not isinstance(doc, dict) or doc.get("id") != cid:
                raise ValueError(
                    f"its id is {doc.get('id') if isinstance(doc, dict) else None!r}, not {cid!r}"
                )
        except (ValueError, ObjectNotFound) as e:
            report.findings.append(Finding(key, "invalid", str(e), f"calibration:{cid}"))
            continue
        report.calibrations += 1
        report.checked += 1
    return owned


def deep_check(store: ObjectStore, workers: int = 8) -> CheckReport:
    """Read and verify every object of the lake (see the module docstring); changes nothing."""
    listing = store.list_info("")
    report = CheckReport(store.url)
    valid: set[str] = set()
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        owned = _check_demos(store, listing, report, pool, valid)
        owned |= _check_knowledge(store, listing, report, pool)
    owned |= _check_calibrations(store, listing, report)
    _check_index(store, valid, report)
    for key in sorted(k for k in listing if k.startswith("demos/") and k not in owned):
        demo = re.match(r"^demos/([0-9a-f]{64})", key)
        owner = f"demo:{demo.group(1)}" if demo else ""
        report.findings.append(Finding(key, "orphan", "no valid metadata lists it (not visible)", owner))
    return report


def _check_index(store: ObjectStore, valid: set[str], report: CheckReport) -> None:
    """The catalog index against the valid metadata: every demo in it once, nothing else, every
    file readable. Findings are owned by ``index`` (:func:`repair` rebuilds it)."""
    from hil.lake import index
    from hil.lake.records import meta_key

    try:
        indexed = index.demo_ids(store)
    except index.IndexMissing:
        if valid:
            report.findings.append(
                Finding(index.PREFIX, "index", f"no catalog index for {len(valid)} demos", "index")
            )
        return
    except index.IndexUnavailable as e:
        report.findings.append(Finding(index.PREFIX, "index", str(e), "index"))
        return
    for demo_id in sorted(valid - indexed):
        report.findings.append(
            Finding(meta_key(demo_id), "index", "not in the catalog index (queries miss it)", "index")
        )
    for demo_id in sorted(indexed - valid):
        report.findings.append(
            Finding(
                index.PREFIX, "index", f"lists demo {demo_id}, whose metadata is missing or invalid", "index"
            )
        )


# ------------------------------------------------------------------------------------------ repair


@dataclass
class RepairReport:
    """What :func:`repair` fixed (``repaired``: key -> local source) and could not (``unrepaired``)."""

    url: str
    before: CheckReport
    repaired: dict[str, str] = field(default_factory=dict)
    unrepaired: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Nothing left unrepaired."""
        return not self.unrepaired

    def to_json(self) -> dict[str, Any]:
        return {
            "lake": self.url,
            "ok": self.ok,
            "found": len(self.before.findings),
            "repaired": self.repaired,
            "unrepaired": [f.__dict__ for f in self.unrepaired],
        }


def local_copies(sources: Iterable[Path]) -> tuple[dict[str, Path], list[Path]]:
    """Local bags by demo id, and knowledge directories (any directory holding a ``MANIFEST.sha256``),
    found under ``sources`` (files or directories, searched recursively). Other files are skipped."""
    from hil.ingest import IngestError, bag_kind, sha256_of_bag

    bags: dict[str, Path] = {}
    knowledge: list[Path] = []
    seen: set[Path] = set()

    def visit(p: Path, depth: int) -> None:
        rp = p.resolve()
        if rp in seen or depth > 8:
            return
        seen.add(rp)
        if p.is_dir() and (p / MANIFEST).is_file():
            knowledge.append(p)
        elif p.is_dir() and (p / "metadata.yaml").is_file():
            with contextlib.suppress(IngestError, OSError):
                bags[sha256_of_bag(p)] = p
        elif p.is_dir():
            for child in sorted(p.iterdir()):
                if not child.name.startswith("."):
                    visit(child, depth + 1)
        elif p.suffix.lower() in (".bag", ".mcap", ".db3"):
            with contextlib.suppress(IngestError, OSError):
                bag_kind(p)
                bags[sha256_of_bag(p)] = p

    for s in sources:
        if Path(s).exists():
            visit(Path(s), 0)
    return bags, knowledge


def repair(store: ObjectStore, sources: Sequence[Path], workers: int = 8) -> RepairReport:
    """Check the lake deeply and re-push every damaged demo or model that a local copy under
    ``sources`` can fix (see the module docstring); returns what was repaired (by the check after the
    repair, not by what was attempted) and what still is not."""
    from hil.lake.push import push_bag

    before = deep_check(store, workers)
    out = RepairReport(store.url, before)
    bags, knowledge = local_copies(sources)
    used: dict[str, str] = {}
    owners = list(dict.fromkeys(f.owner for f in before.findings if f.owner))
    for owner in owners:
        kind, _, ident = owner.partition(":")
        if kind == "demo" and ident in bags:
            push_bag(store, bags[ident])
            used[owner] = str(bags[ident])
        elif kind == "model":
            local = next((d for d in knowledge if id_matches(ident, d)), None)
            if local is not None:
                push_knowledge(store, local, ident)
                used[owner] = str(local)
    if "index" in owners or any(o.startswith("demo:") for o in used):
        from hil.lake import index
        from hil.lake.catalog import json_records

        index.reindex(store, lambda: json_records(store, workers=workers))  # the index follows the JSON
        used["index"] = "the lake's metadata JSON"
    after = deep_check(store, workers)
    left = {f.key for f in after.findings}
    out.repaired = {f.key: used[f.owner] for f in before.findings if f.key not in left and f.owner in used}
    out.unrepaired = list(after.findings)
    return out
