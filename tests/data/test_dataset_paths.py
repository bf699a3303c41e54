"""A dataset cannot make ervla read outside its folder: every path its metadata supplies (info.json
templates, meta/ervla.json side tables, image paths in rows, the values filled into templates) goes
through `ervla.paths.contained`, and escapes are one named error (issue 28 item 3)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ervla.cli import main
from ervla.data.lerobot import LeRobotSource, write_lerobot_dataset
from ervla.data.synthetic import make_episode
from ervla.paths import PathEscapeError, contained, expand_template


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("paths") / "ds"
    eps = [make_episode(seed=i, length=8, image_size=(32, 32), episode_id=f"e{i}") for i in range(2)]
    return write_lerobot_dataset(eps, root, progress=False)


def copy_of(clean: Path, tmp_path: Path) -> Path:
    import shutil

    dst = tmp_path / "ds"
    shutil.copytree(clean, dst)
    return dst


def edit_info(root: Path, **fields) -> None:
    p = root / "meta" / "info.json"
    info = json.loads(p.read_text())
    info.update(fields)
    p.write_text(json.dumps(info))


def outside_copy(root: Path, tmp_path: Path) -> Path:
    """The dataset's data files placed outside the dataset, as a hostile template would reach them."""
    import shutil

    out = tmp_path / "outside"
    shutil.copytree(root / "data", out / "data")
    return out


@pytest.mark.parametrize(
    "template",
    [
        "../outside/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "ABSOLUTE",  # replaced by the absolute path of the outside copy
        "data/../../outside/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    ],
)
def test_data_path_outside_the_root_is_a_named_error(clean, tmp_path, template):
    root = copy_of(clean, tmp_path)
    out = outside_copy(root, tmp_path)
    if template == "ABSOLUTE":
        template = str(out / "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    edit_info(root, data_path=template)
    with pytest.raises(PathEscapeError, match=r"meta/info.json data_path = .*(absolute|'\.\.')"):
        LeRobotSource(root)


def test_video_path_through_a_symlink_out_is_a_named_error(clean, tmp_path):
    root = copy_of(clean, tmp_path)
    out = tmp_path / "elsewhere"
    os.rename(root / "videos", out)
    os.symlink(out, root / "videos")  # every component is inside, but the folder is a link out
    with pytest.raises(PathEscapeError, match=r"meta/info.json video_path = .*resolves .*outside"):
        LeRobotSource(root)


def test_template_placeholders_are_bounded(clean, tmp_path):
    root = copy_of(clean, tmp_path)
    edit_info(root, data_path="data/{chunk_index:>1000000000}/f.parquet")  # a 1 GB padding request
    with pytest.raises(ValueError, match=r"data_path .* placeholder"):
        LeRobotSource(root)
    edit_info(root, data_path="data/{chunk_index.__class__}/f.parquet")
    with pytest.raises(ValueError, match=r"data_path .* placeholder"):
        LeRobotSource(root)


def test_episode_metadata_values_cannot_climb(clean, tmp_path):
    """The values filled into a template come from meta/episodes: a string there is refused too."""
    root = copy_of(clean, tmp_path)
    edit_info(root, data_path="data/{chunk_index}/{file_index}.parquet")
    f = next((root / "meta" / "episodes").glob("*/*.parquet"))
    t = pq.read_table(f)
    i = t.column_names.index("data/chunk_index")
    t = t.set_column(i, "data/chunk_index", pa.array(["../.."] * t.num_rows))
    pq.write_table(t, f)
    with pytest.raises(ValueError, match=r"chunk_index = '\.\./\.\.' is not an integer"):
        LeRobotSource(root)


def test_ervla_meta_paths_are_contained(clean, tmp_path):
    root = copy_of(clean, tmp_path)
    p = root / "meta" / "ervla.json"
    meta = json.loads(p.read_text())
    meta["boxes_path"] = "/etc/{chunk_index}{file_index}"
    p.write_text(json.dumps(meta))
    with pytest.raises(PathEscapeError, match=r"meta/ervla.json boxes_path = '/etc/.*absolute"):
        LeRobotSource(root)


def test_inspect_and_corpus_build_refuse_by_name(clean, tmp_path, capsys):
    root = copy_of(clean, tmp_path)
    outside_copy(root, tmp_path)
    edit_info(root, data_path="../outside/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    assert main(["inspect", str(root)]) != 0
    err = capsys.readouterr().err
    assert "data_path" in err and "'..'" in err and "Traceback" not in err
    assert main(["corpus", "build", str(root), "--out", str(tmp_path / "c"), "--no-annotations"]) != 0
    err = capsys.readouterr().err
    assert "data_path" in err and "Traceback" not in err
    assert not (tmp_path / "c").exists()


def test_contained_helper(tmp_path):
    (tmp_path / "root" / "a").mkdir(parents=True)
    os.symlink("/", tmp_path / "root" / "up")
    assert contained(tmp_path / "root", "a/b.txt", "f") == tmp_path / "root" / "a" / "b.txt"
    # percent-encoding is not decoded: a folder literally named "%2e%2e" is inside the root
    assert contained(tmp_path / "root", "%2e%2e/x", "f") == tmp_path / "root" / "%2e%2e" / "x"
    for bad, why in [
        ("/etc/passwd", "absolute"),
        ("a/../../x", r"'\.\.'"),
        ("..\\x", r"'\.\.'"),
        ("up/etc/passwd", "outside"),
        ("a/\x00", "NUL"),
        ("~/x", "absolute"),
    ]:
        with pytest.raises(PathEscapeError, match=why):
            contained(tmp_path / "root", bad, "meta/info.json data_path")
    with pytest.raises(PathEscapeError) as e:
        contained(tmp_path / "root", "../" * 1000, "field")
    assert len(str(e.value)) < 600  # the value is quoted as a bounded prefix


def test_expand_template():
    assert expand_template("c-{chunk_index:03d}/{file_index}", "f", chunk_index=3, file_index=7) == "c-003/7"
    with pytest.raises(ValueError, match="placeholder"):
        expand_template("{0}", "f", chunk_index=1)
    with pytest.raises(ValueError, match="placeholder"):
        expand_template("{other}", "f", chunk_index=1)


def test_image_paths_in_rows_are_contained(tmp_path):
    """An image feature whose row has no bytes reads its `path`: one pointing out is a problem of that
    episode (the old code read the outside file as the frame)."""
    from test_lerobot import LIBERO_SPEC, build_foreign_v3

    from ervla.data.spec import EmbodimentSpec

    root = tmp_path / "libero"
    build_foreign_v3(root)
    (tmp_path / "secret.png").write_bytes(b"outside the dataset")
    f = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(f)
    key = "observation.images.wrist_image"
    rows = t[key].to_pylist()
    eps = t["episode_index"].to_pylist()
    rows = [{"bytes": None, "path": "../secret.png"} if e == 1 else r for r, e in zip(rows, eps, strict=True)]
    t = t.set_column(t.column_names.index(key), key, pa.array(rows, t.schema.field(key).type))
    pq.write_table(t, f)
    src = LeRobotSource(root, spec=EmbodimentSpec.from_dict(LIBERO_SPEC))
    probs = src.problems()
    assert probs[0] == []
    assert [p.field for p in probs[1]] == ["frames.wrist"]
    assert "path = '../secret.png' climbs out with '..'" in probs[1][0].value


@pytest.mark.parametrize("how", ["external_link", "virtual", "external_storage"])
def test_hdf5_links_out_of_the_folder_are_refused(tmp_path, how):
    """HDF5 can make h5py read other files (external links, virtual datasets, external raw storage): a demo
    file whose data comes from outside its folder is refused by name (the old code read the outside file)."""
    import h5py
    import numpy as np
    from test_hdf5 import libero_file, spec_with

    from ervla.data.hdf5 import Hdf5Source

    (tmp_path / "outside").mkdir()
    secret = tmp_path / "outside" / "secret.hdf5"
    with h5py.File(secret, "w") as f:
        f["rgb"] = np.zeros((5, 12, 16, 3), np.uint8)
    raw = tmp_path / "outside" / "raw.bin"
    raw.write_bytes(bytes(5 * 12 * 16 * 3))
    (tmp_path / "ds").mkdir()
    path = libero_file(tmp_path / "ds" / "x_demo.hdf5", T=5)
    with h5py.File(path, "a") as f:
        name = "data/demo_0/obs/agentview_rgb"
        del f[name]
        if how == "external_link":
            f[name] = h5py.ExternalLink("../outside/secret.hdf5", "/rgb")
        elif how == "virtual":
            layout = h5py.VirtualLayout(shape=(5, 12, 16, 3), dtype=np.uint8)
            layout[:] = h5py.VirtualSource(str(secret), "rgb", shape=(5, 12, 16, 3))
            f.create_virtual_dataset(name, layout)
        else:
            f.create_dataset(
                name, shape=(5, 12, 16, 3), dtype=np.uint8, external=[(str(raw), 0, h5py.h5f.UNLIMITED)]
            )
    with pytest.raises(PathEscapeError, match=r"x_demo.hdf5: .*agentview_rgb.* climbs out with '\.\.'"):
        Hdf5Source(path, spec_with("libero_hdf5"))
