"""Hugging Face Hub ids where a local folder is expected: datasets, checkpoints and backbones by `repo_id`.

`resolve(ref, repo_type)` returns a local folder for `ref`:
  - an existing local path is returned as is;
  - `org/name` (optionally `org/name@revision`) goes through `huggingface_hub.snapshot_download`, which
    reuses the local cache (HF_HOME / HF_HUB_CACHE) and honours offline mode (HF_HUB_OFFLINE=1): offline,
    only what is already cached is used, and a miss is one error that says so;
  - anything else (`runs/x` that does not exist, `./x`, `/x`) is a missing local folder, named with a fix.

`push(folder, repo_id, repo_type)` uploads a checkpoint or an annotated dataset folder (`--push-to-hub`).
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Literal

from ervla.paths import contained

logger = logging.getLogger(__name__)

RepoType = Literal["model", "dataset"]
# what the Hub accepts as a repo id: one '/', letters, digits, '-', '_', '.', no leading '.' or '-'
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]{0,95}/[A-Za-z0-9][\w.-]{0,95}(@[\w./-]+)?$")
# a ref that could look like a Hub id with a revision: checked by `check_hub_ref` before any path is built
_LOOSE_REF = re.compile(r"^[A-Za-z0-9][^/@\s]{0,95}/[^/@\s]{1,96}@")
# first path components that mean "a folder of this project", never a Hub organisation
_LOCAL_ROOTS = {"runs", "data", "outputs", "tmp", "checkpoints"}
# files a model repo needs here (safetensors only: .bin / .pt pickles are never fetched, never loaded)
MODEL_FILES = ["*.json", "*.safetensors", "*.txt", "*.model", "*.jinja", "*.tiktoken"]


def is_repo_id(ref: str | os.PathLike) -> bool:
    """True for `org/name` or `org/name@rev` that is not an existing path and does not look like a folder."""
    s = str(ref)
    if Path(s).expanduser().exists() or s.startswith((".", "/", "~")) or not _REPO_ID.match(s):
        return False
    return s.split("/", 1)[0] not in _LOCAL_ROOTS


def check_hub_ref(ref: str, arg: str) -> None:
    """Refuse a repo id or revision that could climb out of the Hugging Face cache, before any path is built
    from it: huggingface_hub joins the revision under <cache>/<repo>/refs/ and the ref's content under
    snapshots/, so a `..` (or a backslash, an empty or absolute component) would read outside the cache.
    A revision may hold '/' (branch names such as feature/x, refs/pr/1), never a '..' component."""
    from ervla.untrusted import quote

    repo_id, at, revision = ref.partition("@")
    if ".." in repo_id or "\\" in repo_id or repo_id.count("/") != 1:
        raise ValueError(
            f"{arg}: repo id {quote(repo_id)} contains '..', a backslash or more than one '/'; a Hub id is "
            "owner/name"
        )
    parts = revision.split("/")
    if at and (".." in revision or "\\" in revision or "" in parts or any(p in (".", "~") for p in parts)):
        raise ValueError(
            f"{arg}: revision {quote(revision)} contains '..', a backslash or an empty or '.' path part; "
            "give a branch, tag or commit hash (owner/name@main, @v1.0, @<40-hex commit>)"
        )


def offline() -> bool:
    """HF_HUB_OFFLINE (or the older TRANSFORMERS_OFFLINE / HF_DATASETS_OFFLINE) set to a true value."""
    names = ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_DATASETS_OFFLINE")
    return any(os.environ.get(n, "").strip().lower() in ("1", "true", "yes", "on") for n in names)


def cache_dir() -> str | None:
    """HF_HUB_CACHE, else HF_HOME/hub, read now (huggingface_hub reads them once, at its import)."""
    if os.environ.get("HF_HUB_CACHE"):
        return os.environ["HF_HUB_CACHE"]
    if os.environ.get("HF_HOME"):
        return str(Path(os.environ["HF_HOME"]) / "hub")
    return None


def resolve(
    ref: str | os.PathLike, repo_type: RepoType = "dataset", what: str = "dataset", flag: str = "DATASET"
) -> Path:
    """A local folder for `ref` (a path, or a Hub repo id fetched through the cache). `what`/`flag` name the
    argument in errors, e.g. resolve(x, "model", "checkpoint", "--checkpoint")."""
    s = str(ref)
    path = Path(s).expanduser()
    if path.exists():
        return path
    arg = f"{flag}{s}" if flag.endswith("=") else f"{flag} {s}"  # how the user wrote it
    if _LOOSE_REF.match(s) or is_repo_id(s):
        check_hub_ref(s, arg)
    if not is_repo_id(s):
        raise FileNotFoundError(
            f"{arg}: this {what} does not exist locally (and is not a Hub id org/name); "
            "check the path, or give a Hugging Face repo id"
        )
    repo_id, _, revision = s.partition("@")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import (
        GatedRepoError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    is_offline = offline()
    try:
        local = snapshot_download(
            repo_id,
            repo_type=repo_type,
            revision=revision or None,
            local_files_only=is_offline,
            cache_dir=cache_dir(),
            allow_patterns=MODEL_FILES if repo_type == "model" else None,
        )
    except LocalEntryNotFoundError:
        if is_offline:
            raise FileNotFoundError(
                f"{arg}: not in the local Hugging Face cache and HF_HUB_OFFLINE=1; download it once "
                f"online (hf download {repo_id} --repo-type {repo_type}) or unset HF_HUB_OFFLINE"
            ) from None
        raise FileNotFoundError(
            f"{arg}: the Hub cannot be reached and the {what} is not cached; connect, or set HF_HOME "
            "to a cache that has it"
        ) from None
    except (RepositoryNotFoundError, GatedRepoError):
        raise FileNotFoundError(
            f"{arg}: no {repo_type} repo {repo_id!r} on the Hub (or it is private/gated: "
            "`hf auth login`); a local folder of that name does not exist either"
        ) from None
    except RevisionNotFoundError:
        raise FileNotFoundError(f"{arg}: repo {repo_id!r} has no revision {revision!r}") from None
    root = cache_dir()
    if root is None:
        from huggingface_hub import constants

        root = constants.HF_HUB_CACHE
    # what came back must be a folder of the cache (a symlinked cache folder is fine: resolved both sides)
    contained(root, os.path.relpath(Path(local).resolve(), Path(root).resolve()), f"{arg}: the snapshot")
    logger.info("%s %s -> %s", what, s, local)
    return Path(local)


def push(
    folder: str | os.PathLike,
    repo_id: str,
    repo_type: RepoType = "model",
    private: bool = False,
    message: str = "ervla upload",
) -> str:
    """Upload `folder` to `repo_id` (created when missing); returns the commit URL."""
    if not _REPO_ID.match(repo_id) or "@" in repo_id:
        raise ValueError(f"--push-to-hub {repo_id!r}: expected a Hub repo id org/name")
    check_hub_ref(repo_id, f"--push-to-hub {repo_id}")
    if offline():
        raise ValueError(f"--push-to-hub {repo_id}: HF_HUB_OFFLINE=1 forbids uploads; unset it to push")
    from huggingface_hub import HfApi

    api = HfApi()
    api.create_repo(repo_id, repo_type=repo_type, private=private, exist_ok=True)
    info = api.upload_folder(
        folder_path=str(folder), repo_id=repo_id, repo_type=repo_type, commit_message=message
    )
    logger.info("pushed %s to %s", folder, info)
    return str(info)
