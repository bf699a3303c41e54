"""`ervla view DATASET`: one self-contained HTML page with frames, actions over time and the CoT fields."""

from __future__ import annotations

import json
import os
import re

import pytest

from ervla.cli import main


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    from ervla.annotate.runner import annotate_dataset
    from ervla.data.lerobot import write_lerobot_dataset
    from ervla.data.synthetic import make_episode

    root = tmp_path_factory.mktemp("view") / "ds"
    eps = [make_episode(seed=i, length=12, image_size=(32, 48), episode_id=str(i)) for i in range(2)]
    write_lerobot_dataset(eps, root)
    assert annotate_dataset(root, workers=1, episodes=[0]).annotated == 1  # episode 1 left unannotated
    return root


def page_data(html: str) -> list[dict]:
    blobs = re.findall(r'<script class="data" type="application/json">(.*?)</script>', html, re.S)
    return [json.loads(b.replace("<\\/", "</")) for b in blobs]


def test_view_writes_a_self_contained_page(annotated, tmp_path, capsys):
    out = tmp_path / "view.html"
    old = os.umask(0o022)
    try:
        assert (
            main(["view", str(annotated), "--out", str(out), "--episodes", "0", "1", "--max-frames", "8"])
            == 0
        )
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644  # honours the umask (atomic writes used to give 0600)
    html = out.read_text()
    # nothing to fetch: frames are data URIs, the charts inline SVG (the xmlns is a name, not a request)
    assert not re.findall(r"(?:src|href)=\"https?:", html) and "<script src" not in html
    ep0, ep1 = page_data(html)
    assert len(ep0["t"]) == 8 and ep0["t"][0] == 0 and ep0["t"][-1] == 11 and ep0["length"] == 12
    assert len(ep0["frames"]) == 3 and all(f.startswith("data:image/jpeg;base64,") for f in ep0["frames"][0])
    fields = {k for rows in ep0["cot"] for k, _ in rows}
    assert {"Understanding.goal", "Planning.subtask_name", "Acting.movement_description"} <= fields
    assert ep1["cot"][0] == [["CoT", "(no annotation for this frame)"]]
    assert "8 of 12 frames annotated" not in html and "12 of 12 frames annotated" in html
    assert "not annotated" in html  # episode 1
    # one labelled line per action dimension, with a legend entry of the same colour
    action_svg = html.split('<svg class="chart"')[1]
    assert action_svg.count("<polyline") == 7 and "main.pos.x" in action_svg and "main.gripper" in action_svg


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--episodes", "5"], "error: --episodes 5: out of range; {ds} has 2 episodes (0..)"),
        (
            ["--views", "top"],
            "error: --views ['top']: not cameras of the episode; choose from ['front', 'side', 'wrist']",
        ),
    ],
)
def test_view_mistakes_are_one_line(annotated, tmp_path, capsys, argv, message):
    assert main(["view", str(annotated), "--out", str(tmp_path / "v.html"), *argv]) == 2
    err = capsys.readouterr().err
    assert message.format(ds=annotated) in err and "Traceback" not in err
