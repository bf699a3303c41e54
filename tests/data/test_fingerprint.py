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
