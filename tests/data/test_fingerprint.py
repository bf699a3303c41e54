"""Episode content fingerprints (`ervla.data.fingerprint`): stable across reads and folders, changed by any
edit of what annotation reads, computed without decoding pixels."""

from __future__ import annotations

import dataclasses
import shutil

import h5py
import numpy as np
from test_hdf5 import libero_file, spec_with

from ervla.data.fingerprint import episode_fingerprint
from ervla.data.hdf5 import Hdf5Source
from ervla.data.lerobot import LeRobotSource, write_lerobot_dataset
from ervla.data.synthetic import make_episode


def test_stable_across_reads_and_a_moved_copy_and_changed_by_any_field(tmp_path):
    eps = [make_episode(seed=i, length=8, image_size=(32, 32), episode_id=str(i)) for i in range(2)]
    root = write_lerobot_dataset(eps, tmp_path / "a", progress=False)
    fp = [episode_fingerprint(LeRobotSource(root).episode(i)) for i in range(2)]
    assert fp[0] != fp[1]
    assert fp == [episode_fingerprint(ep) for ep in LeRobotSource(root)]
    shutil.copytree(root, tmp_path / "b")  # metadata names the folder; the fingerprint does not
    assert fp == [episode_fingerprint(ep) for ep in LeRobotSource(tmp_path / "b")]
    ep = eps[0]
    arm = ep.arms["main"]
    for changed in (
        dataclasses.replace(ep, instruction=ep.instruction + " now"),
        dataclasses.replace(ep, actions=ep.actions + np.float32(1e-3)),
        dataclasses.replace(ep, arms={"main": dataclasses.replace(arm, gripper=arm.gripper[::-1].copy())}),
        dataclasses.replace(ep, frames={**ep.frames, "front": ep.frames["front"][::-1].copy()}),
    ):
        assert episode_fingerprint(changed) != episode_fingerprint(ep)


def test_hdf5_frames_fingerprint_their_stored_pixels(tmp_path):
    path = libero_file(tmp_path / "x_demo.hdf5", T=6)

    def fingerprint() -> str:
        src = Hdf5Source(path, spec_with("libero_hdf5"))
        try:
            return episode_fingerprint(src.episode(0))
        finally:
            src.close()

    fp = fingerprint()
    assert fp == fingerprint()
    with h5py.File(path, "a") as f:
        f["data/demo_0/obs/agentview_rgb"][2, 0, 0, 0] ^= 1
    assert fingerprint() != fp


def test_editing_one_episode_of_a_shared_video_file_changes_only_its_fingerprint(tmp_path):
    """v3 files hold many episodes: the fingerprint digests an episode's own packets, so another episode's
    re-encoded segment (same lengths, other frames) leaves it unchanged, and a resumed annotation redoes
    exactly the edited episode."""
    import hashlib

    def build(root, seeds):
        eps = [
            make_episode(seed=s, length=20, image_size=(32, 32), episode_id=str(i))
            for i, s in enumerate(seeds)
        ]
        return write_lerobot_dataset(eps, root, progress=False)

    a, b = build(tmp_path / "a", (0, 1, 2)), build(tmp_path / "b", (0, 7, 2))  # episode 1 differs
    again = build(tmp_path / "again", (0, 1, 2))
    videos = sorted(p.relative_to(a) for p in a.rglob("*.mp4"))
    digest = lambda root, v: hashlib.sha256((root / v).read_bytes()).hexdigest()  # noqa: E731
    assert [digest(a, v) for v in videos] == [
        digest(again, v) for v in videos
    ]  # the encoder is deterministic
    before = [episode_fingerprint(ep) for ep in LeRobotSource(a)]
    for v in videos:  # the videos of b (episode 1 re-encoded from other frames) over a's
        shutil.copyfile(b / v, a / v)
    after = [episode_fingerprint(ep) for ep in LeRobotSource(a)]
    assert [x == y for x, y in zip(before, after, strict=True)] == [True, False, True]
