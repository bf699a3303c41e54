"""Paths that a dataset, a Hub id or an earlier run supplies, kept inside the folder they belong to.

`contained(root, relative, field)` is the one check every reader makes before it opens a path it did not
choose itself (a LeRobot `info.json` template, a side-table path in `meta/ervla.json`, an image path stored
in a parquet row): absolute paths, `..` components, NUL bytes and paths whose symlinks resolve outside
`root` are a `PathEscapeError` naming the field and (a bounded prefix of) the value. Nothing is decoded:
`%2e%2e` is a folder literally named so, inside the root.

`expand_template(template, field, **values)` formats such a template with only the placeholders it may use
(no attribute or index access, a short numeric format spec), so a template cannot ask for a gigabyte of
padding or walk an object's attributes.

`files_of(folder)` / `remove_leftovers(folder, before)`: replacing an output folder in place (`ervla eval
--overwrite`): list what the old run left, write the new run, then delete the old files the new run did
not rewrite, never following a symlink out of the folder.
"""

from __future__ import annotations

import logging
import os
import re
import string
from collections.abc import Collection
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

from ervla.untrusted import quote  # the one bounded quote of a hostile value

logger = logging.getLogger(__name__)

_SPEC = re.compile(r"^0?\d{0,2}d?$")  # the format specs LeRobot templates use ("03d", "06d", "")


class PathEscapeError(ValueError):
    """A path a dataset or id supplies is absolute, climbs with `..`, or resolves outside its root."""


def contained(root: str | os.PathLike, relative: str | os.PathLike, field: str) -> Path:
    """`root / relative` when it stays inside `root` after symlink resolution, else PathEscapeError.

    field: where the value came from, e.g. "meta/info.json data_path" (named in the error with the value).
    Returns the unresolved `root / relative` (messages keep the paths users know)."""
    text = os.fspath(relative)
    if not isinstance(text, str):
        text = os.fsdecode(text)
    why = None
    if "\x00" in text:
        why = "contains a NUL byte"
    elif not text.strip():
        why = "is empty"
    elif PurePosixPath(text).is_absolute() or PureWindowsPath(text).is_absolute() or text.startswith("~"):
        why = "is absolute"
    elif ".." in PurePosixPath(text.replace("\\", "/")).parts:
        why = "climbs out with '..'"
    root_path = Path(root)
    path = root_path / text
    if why is None:
        base = root_path.resolve()
        if not path.resolve().is_relative_to(base):
            why = f"resolves (through a symlink) to {quote(str(path.resolve()))}, outside {base}"
    if why is not None:
        raise PathEscapeError(
            f"{field} = {quote(text)} {why}; a dataset may only name files inside its own folder "
            f"{root_path}: fix the value (a relative path below the root) or restore the original file"
        )
    return path


def expand_template(template: object, field: str, text: Collection[str] = (), **values: Any) -> str:
    """`template.format(**values)` for a path template whose placeholders must be among `values`: integers,
    except the placeholders named in `text` (a feature key such as `video_key`), which are strings."""
    if not isinstance(template, str):
        raise PathEscapeError(f"{field} = {quote(template)} is not a string; give a path template")
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as e:
        raise PathEscapeError(f"{field} = {quote(template)} is not a valid template ({e})") from None
    for _, name, spec, conv in parts:
        if name is None:
            continue
        if name not in values or conv is not None or not _SPEC.match(spec or "") or (name in text and spec):
            used = "{" + name + (f"!{conv}" if conv else "") + (f":{spec}" if spec else "") + "}"
            raise PathEscapeError(
                f"{field} = {quote(template)} uses the placeholder {quote(used)}; a template may use only "
                f"{sorted('{' + k + '}' for k in values)}, with at most a short numeric format such as :03d"
            )
    for k, v in values.items():
        if not isinstance(v, str) if k in text else isinstance(v, bool) or not hasattr(v, "__index__"):
            kind = "a string" if k in text else "an integer"
            raise PathEscapeError(f"{field}: {k} = {quote(v)} is not {kind}; the metadata is damaged")
    return template.format(**{k: v if k in text else int(v) for k, v in values.items()})


def files_of(folder: str | os.PathLike) -> dict[str, tuple[int, int, int]]:
    """Every file and symlink below `folder` (symlinks not followed) -> (inode, mtime_ns, size)."""
    root = Path(folder)
    out: dict[str, tuple[int, int, int]] = {}
    if not root.is_dir():
        return out
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        links = [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]
        for name in [*filenames, *links]:
            p = os.path.join(dirpath, name)
            st = os.lstat(p)
            out[os.path.relpath(p, root)] = (st.st_ino, st.st_mtime_ns, st.st_size)
    return out


def remove_leftovers(folder: str | os.PathLike, before: dict[str, tuple[int, int, int]]) -> list[str]:
    """Delete the files of `before` (`files_of` taken before a new run wrote into `folder`) that are still
    the same file (not rewritten by the new run), then the folders that left empty; returns what went.
    Only paths below `folder` are touched and a symlink is removed as a link, never followed."""
    root = Path(folder)
    base = root.resolve()
    removed, emptied = [], set()
    for rel, ident in sorted(before.items()):
        p = root / rel
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            continue
        parent = p.parent.resolve()
        if (st.st_ino, st.st_mtime_ns, st.st_size) != ident or not parent.is_relative_to(base):
            continue  # rewritten by the new run, or its folder was swapped for a link out meanwhile
        p.unlink()
        removed.append(rel)
        emptied.update(PurePosixPath(rel).parents)
    for d in sorted((root / q for q in emptied if str(q) != "."), key=lambda d: -len(d.parts)):
        if d.is_dir() and not d.is_symlink() and not any(d.iterdir()):
            d.rmdir()  # a folder the old run made and the new one did not use
    if removed:
        logger.info("%s: removed %d file(s) the previous run left (e.g. %s)", root, len(removed), removed[0])
    return removed
