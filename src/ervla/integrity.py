"""Checkpoint integrity: a manifest of the files a policy folder's loader reads, whole safetensors files,
state dicts that fit their model key by key.

    write_manifest(folder)     at save time: ervla_manifest.json lists every file (relative path, bytes,
                               sha256) and the folder's fingerprint; written atomically, last
    verify_manifest(folder)    before loading: every listed file present with its bytes and sha256, no
                               unlisted file; the first mismatch (in sorted path order) is a
                               `CheckpointError` naming it; a folder without a manifest (written before
                               manifests existed) loads with a warning that it is unverified
    check_safetensors(file)    a truncated or padded file is a one-line error naming it, before any
                               library parses it
    check_state_dict(...)      missing, unexpected and shape-mismatched keys are one error naming the file

The fingerprint is sha256 over the sorted "relative path NUL sha256(content) LF" lines of every covered
file, so it changes with any byte, name, added or removed file, and it is what `ervla serve` advertises.
Covered: every regular file below the folder (symlinks followed: a Hub cache snapshot is all links)
except the manifest itself, `train_state/` (the optimizer / RNG state only `--resume` reads, too large to
hash at every save) and hidden entries (`.cache/` of `hf download --local-dir`, `.gitattributes`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from ervla.io_utils import atomic_write_json

logger = logging.getLogger(__name__)

MANIFEST_FILE = "ervla_manifest.json"
MANIFEST_FORMAT = "ervla.manifest/1"
UNCOVERED_DIRS = ("train_state",)  # top-level folders the manifest leaves out (resume state)
_SHOWN = 5  # keys quoted in an error before "... (N in all)"
# bytes per element of each safetensors dtype
_DTYPE_BYTES = {
    "BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "F8_E8M0": 1,
    "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
    "I32": 4, "U32": 4, "F32": 4,
    "I64": 8, "U64": 8, "F64": 8,
}  # fmt: skip
RESAVE_HINT = (
    "restore the folder's files (re-download or re-copy the checkpoint), or re-save it from a good copy"
)


def manifest_hint(root: Path) -> str:
    """RESAVE_HINT plus the explicit way to accept a deliberate change (rewrite the manifest)."""
    return (
        f"{RESAVE_HINT}; if you changed it on purpose, record the change with "
        f"`python -c \"from ervla.integrity import write_manifest; write_manifest('{root}')\"`"
    )


class CheckpointError(ValueError):
    """A checkpoint's files are incomplete, altered, or do not fit the model they configure."""


# ---------------------------------------------------------------------------------------------------------
# manifest and fingerprint


def covered_files(folder: str | os.PathLike) -> list[str]:
    """Relative POSIX paths of the files the manifest covers (see the module docstring), sorted."""
    root = Path(folder)
    found, seen = [], set()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen:  # a linked folder loop: walked once
            dirnames[:] = []
            continue
        seen.add(real)
        rel_dir = Path(dirpath).relative_to(root)
        top = rel_dir == Path(".")
        dirnames[:] = sorted(
            d for d in dirnames if not d.startswith(".") and not (top and d in UNCOVERED_DIRS)
        )
        for name in filenames:
            rel = (rel_dir / name).as_posix()
            if name.startswith(".") or rel == MANIFEST_FILE:
                continue
            if (Path(dirpath) / name).is_file():  # a dangling link is not a file the loader could read
                found.append(rel)
    return sorted(found)


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def fingerprint_of(digests: Mapping[str, str]) -> str:
    """sha256 over the sorted (relative path, content sha256) pairs."""
    h = hashlib.sha256()
    for rel in sorted(digests):
        h.update(f"{rel}\0{digests[rel]}\n".encode())
    return h.hexdigest()


def build_manifest(folder: str | os.PathLike) -> dict[str, Any]:
    """The manifest of `folder` as it is now: {"format", "fingerprint", "files": {rel: {bytes, sha256}}}."""
    root = Path(folder)
    files = {}
    for rel in covered_files(root):
        p = root / rel
        files[rel] = {"bytes": p.stat().st_size, "sha256": file_sha256(p)}
    fp = fingerprint_of({rel: e["sha256"] for rel, e in files.items()})
    return {"format": MANIFEST_FORMAT, "fingerprint": fp, "files": files}


def write_manifest(folder: str | os.PathLike) -> str:
    """Write `folder`/ervla_manifest.json (atomically) over its current files; returns the fingerprint.
    Call it last, after every file the loader reads is written."""
    manifest = build_manifest(folder)
    atomic_write_json(Path(folder) / MANIFEST_FILE, manifest)
    return manifest["fingerprint"]


def _read_manifest(path: Path) -> dict[str, Any]:
    hint = manifest_hint(path.parent)
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: unreadable manifest ({type(e).__name__}); {hint}") from None
    files = m.get("files") if isinstance(m, dict) else None
    ok = (
        isinstance(m, dict)
        and m.get("format") == MANIFEST_FORMAT
        and isinstance(files, dict)
        and all(
            isinstance(e, dict) and isinstance(e.get("sha256"), str) and type(e.get("bytes")) is int
            for e in files.values()
        )
    )
    if not ok:
        raise CheckpointError(f"{path}: not an {MANIFEST_FORMAT} manifest; {hint}")
    return m


def verify_manifest(folder: str | os.PathLike) -> str | None:
    """Check `folder` against its manifest; returns the fingerprint, or None when it has no manifest (a
    warning says so). Raises `CheckpointError` naming the first file (sorted) that is missing, unlisted,
    of another size or of other content."""
    root = Path(folder)
    path = root / MANIFEST_FILE
    if not path.is_file():
        logger.warning(
            "%s has no %s (written before checkpoints recorded one): its files are UNVERIFIED; re-save it "
            "(ErvlaPolicy.load(...).save(NEW)) to record them",
            root,
            MANIFEST_FILE,
        )
        return None
    hint = manifest_hint(root)
    listed = _read_manifest(path)["files"]
    present = covered_files(root)
    for rel in sorted(set(listed) | set(present)):
        where = root / rel
        if rel not in listed:
            raise CheckpointError(
                f"{where}: not in the checkpoint's manifest ({MANIFEST_FILE}): an added file the loader may "
                f"read; remove it, or {hint}"
            )
        if rel not in present:
            raise CheckpointError(f"{where}: listed in {MANIFEST_FILE} but missing; {hint}")
        size = where.stat().st_size
        if size != listed[rel]["bytes"]:
            raise CheckpointError(
                f"{where}: {size} bytes, but the manifest records {listed[rel]['bytes']} (truncated or "
                f"changed); {hint}"
            )
        if file_sha256(where) != listed[rel]["sha256"]:
            raise CheckpointError(
                f"{where}: its content differs from the manifest's sha256 (altered or corrupt); {hint}"
            )
    return fingerprint_of({rel: e["sha256"] for rel, e in listed.items()})


def verify_checkpoint(folder: str | os.PathLike, verify: bool = True) -> str:
    """The folder's fingerprint: verified against its manifest (`verify_manifest`), or, without a manifest
    or with verify=False, computed over its files as they are (and said to be unverified)."""
    if verify:
        fp = verify_manifest(folder)
        if fp is not None:
            return fp
    else:
        logger.warning("%s: manifest check skipped (verify=False); its files are UNVERIFIED", folder)
    return build_manifest(folder)["fingerprint"]


# ---------------------------------------------------------------------------------------------------------
# safetensors files and state dicts


def check_safetensors(path: str | os.PathLike) -> None:
    """A safetensors file whose header parses and whose tensors exactly fill the file (one
    `CheckpointError` naming it otherwise: truncated, padded, or a header that lies about a tensor)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            n = struct.unpack("<Q", head)[0] if len(head) == 8 else None
            raw = f.read(n) if n is not None and 8 + n <= size else None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e.strerror or e}); {RESAVE_HINT}") from None
    why = _safetensors_problem(size, n, raw)
    if why is not None:
        raise CheckpointError(f"{path}: not a whole safetensors file ({why}); {RESAVE_HINT}")


def _safetensors_problem(size: int, n: int | None, raw: bytes | None) -> str | None:
    if n is None or raw is None:
        return f"{size} bytes, shorter than its header says: truncated"
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return "its header is not JSON: corrupt"
    if not isinstance(header, dict):
        return "its header is not a JSON object: corrupt"
    end = 0
    for name, t in header.items():
        if name == "__metadata__":
            continue
        try:
            begin, stop = t["data_offsets"]
            count = 1
            for d in t["shape"]:
                count *= int(d)
            want = count * _DTYPE_BYTES[t["dtype"]]
        except (TypeError, KeyError, ValueError):
            return f"tensor {name!r} has a malformed header entry: corrupt"
        if stop - begin != want:
            return f"tensor {name!r} spans {stop - begin} bytes, its shape and dtype need {want}: corrupt"
        end = max(end, stop)
    data = size - 8 - n
    if data < end:
        return f"{data} data bytes, its tensors need {end}: truncated"
    if data > end:
        return f"{data - end} bytes after the last tensor: padded or corrupt"
    return None


def _quote(keys: Iterable[str]) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:_SHOWN])
    return shown + (f", ... ({len(keys)} in all)" if len(keys) > _SHOWN else "")


def state_dict_problems(
    missing: Iterable[str],
    unexpected: Iterable[str],
    mismatched: Iterable[tuple[str, tuple[int, ...], tuple[int, ...]]] = (),
) -> str | None:
    """One clause per kind of problem ("2 missing key(s) a, b; ..."), None when there is none.
    mismatched: (key, shape in the file, shape the model wants)."""
    missing, unexpected, mismatched = sorted(missing), sorted(unexpected), sorted(mismatched)
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing key(s) {_quote(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected key(s) {_quote(unexpected)}")
    if mismatched:
        shown = [f"{k} {tuple(a)} in the file vs {tuple(b)} in the model" for k, a, b in mismatched[:_SHOWN]]
        more = f", ... ({len(mismatched)} in all)" if len(mismatched) > _SHOWN else ""
        parts.append(f"{len(mismatched)} key(s) of another shape: {', '.join(shown)}{more}")
    return "; ".join(parts) or None


def check_state_dict(
    where: str | os.PathLike,
    found: Mapping[str, tuple[int, ...]],
    expected: Mapping[str, tuple[int, ...]],
    config: str = "the model config",
) -> None:
    """The file `where` holds exactly the keys `expected` names, each of its shape (key -> shape maps);
    a `CheckpointError` naming the file, the keys and `config` otherwise."""
    mismatched = [
        (k, found[k], expected[k]) for k in found if k in expected and tuple(found[k]) != tuple(expected[k])
    ]
    why = state_dict_problems(set(expected) - set(found), set(found) - set(expected), mismatched)
    if why is not None:
        raise CheckpointError(
            f"{where}: {why}; the weights do not fit {config} (an edited config or a damaged weights file); "
            f"{RESAVE_HINT}"
        )
