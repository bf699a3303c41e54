"""Content fingerprints: what derived data (annotations, corpora) records of the episodes it was built from.

`episode_fingerprint(ep)` is a SHA-256 over everything of an Episode that annotation and training read:
instruction, fps, timestamps, actions and their spec, every arm's state, every camera's calibration, the
ground-truth boxes and masks, and the frames. It leaves out `metadata` (it names the dataset's folder: a
copied or moved dataset keeps its fingerprints) and is computed without decoding a pixel:

- video frames (`VideoFrames.content_digest`): the compressed packets of the episode's segment of its video
  file (from the keyframe it decodes from, times relative to its start) and the codec parameters, so an
  edit of one episode of a many-episode LeRobot v3 file changes that episode's fingerprint only (a whole
  re-encode changes every packet, hence every episode); a file without segment bounds (v2.1) or that
  cannot be demuxed is digested whole (conservative: more is redone, never less);
- encoded images (`ImageFrames`): the bytes of every image; HDF5 frames: the stored pixel bytes;
- in-memory arrays: their bytes.

File digests are kept per process, keyed by (path, inode, size, ctime): ctime changes with every write and
every `os.utime`, so an edit that keeps size and mtime (`cp -p`, `rsync -a`) is hashed again.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ervla.data.episode import Episode

FINGERPRINT_FORMAT = "ervla.episode_fingerprint/1"  # changes when what the fingerprint covers changes
_CHUNK = 1 << 20
_file_digests: dict[tuple[str, int, int, int], str] = {}


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 hex of a file's bytes (cached per process while the file's inode, size and ctime hold)."""
    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_ino, st.st_size, st.st_ctime_ns)
    if key not in _file_digests:
        h = hashlib.sha256()
        with open(p, "rb") as f:
            while block := f.read(_CHUNK):
                h.update(block)
        _file_digests[key] = h.hexdigest()
    return _file_digests[key]


class _Hasher:
    """A SHA-256 fed with tagged parts, so (a, bc) and (ab, c) never collide."""

    def __init__(self) -> None:
        self.h = hashlib.sha256(FINGERPRINT_FORMAT.encode())

    def text(self, tag: str, value: Any) -> None:
        data = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str).encode()
        self.h.update(f"{tag}:{len(data)}:".encode())
        self.h.update(data)

    def array(self, tag: str, value: Any) -> None:
        if value is None:
            self.text(tag, None)
            return
        a = np.ascontiguousarray(np.asarray(value))
        self.text(tag, [a.dtype.str, list(a.shape)])
        self.h.update(a.tobytes())

    def hexdigest(self) -> str:
        return self.h.hexdigest()


def frames_digest(frames: Any) -> str:
    """The content digest of one camera's frames: the object's own `content_digest()` (video, encoded
    images, HDF5) when it has one, else the bytes of the array."""
    own = getattr(frames, "content_digest", None)
    if callable(own):
        return str(own())
    h = _Hasher()
    h.array("pixels", np.asarray(frames))
    return h.hexdigest()


def episode_fingerprint(ep: Episode) -> str:
    """SHA-256 hex over the content of `ep` that derived data depends on (see the module docstring)."""
    h = _Hasher()
    h.text("id", [ep.episode_id, ep.instruction, repr(float(ep.fps))])
    h.array("timestamps", ep.timestamps)
    h.array("actions", ep.actions)
    h.text("action_spec", ep.action_spec.to_dict())
    for name, arm in ep.arms.items():
        h.text("arm", [name, list(arm.tcp_offset)])
        for f in ("ee_pos", "ee_rot", "gripper", "joint_pos"):
            h.array(f, getattr(arm, f))
    for name, cam in ep.cameras.items():
        h.text("camera", [name, cam.width, cam.height, cam.is_wrist, cam.arm])
        h.array("K", cam.K)
        h.array("T_world_cam", cam.T_world_cam)
    for name, fr in ep.frames.items():
        h.text("frames", [name, frames_digest(fr)])
    for cam, objs in sorted((ep.boxes or {}).items()):
        for obj, b in sorted(objs.items()):
            h.text("boxes", [cam, obj])
            h.array("xyxy", b)
    for cam, m in sorted((ep.masks or {}).items()):
        h.text("masks", cam)
        h.array("ids", m)
    h.text("mask_labels", sorted((ep.mask_labels or {}).items()))
    return h.hexdigest()


def combined_fingerprint(parts: Iterable[tuple[str, str | None]]) -> str:
    """One digest of (name, fingerprint) pairs, order-independent (a corpus's source, a set of episodes)."""
    h = hashlib.sha256(FINGERPRINT_FORMAT.encode())
    for name, fp in sorted(parts, key=lambda p: (p[0], p[1] or "")):
        h.update(json.dumps([name, fp]).encode())
    return h.hexdigest()
