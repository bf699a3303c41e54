"""`ervla view DATASET`: one self-contained HTML page with frames, actions over time and the CoT fields."""

from __future__ import annotations

import json
import os
import re
from html.parser import HTMLParser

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


# ---- hostile text is inert ---------------------------------------------------------------------------

EVIL = "<img src=x onerror=alert(1)>"
COT = "<!--<script>"  # in a script: starts the 'escaped' state, where </script> no longer ends it
ALLOWED = {  # every element the page itself writes, and the attributes it gives them
    "html": set(), "head": set(), "meta": {"charset"}, "title": set(), "style": set(), "body": set(),
    "h1": set(), "h2": set(), "h3": set(), "p": set(), "b": {"style"}, "section": {"class", "tabindex"},
    "div": {"class"}, "figure": set(), "figcaption": set(), "img": {"class", "width", "alt"},
    "button": {"class"}, "input": {"class", "type", "min", "max", "value"}, "span": {"class"},
    "table": set(), "tbody": {"class"}, "script": {"class", "type"},
    "svg": {"class", "data-frames", "width", "height", "viewbox", "xmlns", "font-size"},
    "text": {"x", "y", "font-weight", "text-anchor"}, "rect": {"x", "y", "width", "height", "fill", "stroke"},
    "polyline": {"points", "fill", "stroke", "stroke-width"},
    "line": {"class", "x1", "x2", "y1", "y2", "stroke", "stroke-dasharray", "data-x0", "data-w"},
}  # fmt: skip


class Elements(HTMLParser):
    """Every start tag with its attributes, the text of each <script>, and all text (entities decoded)."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict]] = []
        self.scripts: list[str] = []
        self.text: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        self._in_script = tag == "script"
        if self._in_script:
            self.scripts.append("")

    def handle_endtag(self, tag):
        self._in_script = False

    def handle_data(self, data):
        if self._in_script:
            self.scripts[-1] += data
        else:
            self.text.append(data)


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    """A dataset whose folder, camera and task are markup, annotated, with CoT text that is markup too."""
    import dataclasses

    from ervla.annotate.runner import annotate_dataset
    from ervla.data.lerobot import write_lerobot_dataset
    from ervla.data.synthetic import make_episode

    root = tmp_path_factory.mktemp("hostile") / EVIL
    ep = make_episode(seed=0, length=8, image_size=(32, 48), episode_id="0")
    rename = {"side": EVIL}
    ep = dataclasses.replace(
        ep,
        cameras={
            rename.get(k, k): dataclasses.replace(c, name=rename.get(k, k)) for k, c in ep.cameras.items()
        },
        frames={rename.get(k, k): v for k, v in ep.frames.items()},
        boxes={rename.get(k, k): v for k, v in (ep.boxes or {}).items()} or None,
        instruction="pick </script><svg onload=alert(2)> &amp; place",
    )
    write_lerobot_dataset([ep], root)
    assert annotate_dataset(root, workers=1, episodes=[0]).annotated == 1
    doc_path = root / "annotations" / "ecot" / "episodes" / "episode_000000.json"
    doc = json.loads(doc_path.read_text())
    for rec in doc["frames"]:
        rec["ecot"]["Planning"]["subtask_reasoning"] = COT
        rec["ecot"]["Acting"]["movement_description"] = "up\u2028</script><style>*{display:none}</style>"
        rec["ecot"]["Planning"]['<b onclick="x()">'] = "-->"
    doc_path.write_text(json.dumps(doc))
    return root


def test_hostile_names_tasks_and_cot_are_inert_in_the_page(hostile, tmp_path):
    out = tmp_path / "view.html"
    assert main(["view", str(hostile), "--out", str(out), "--max-frames", "4"]) == 0
    page = out.read_text()
    parsed = Elements()
    parsed.feed(page)
    unexpected = [(t, a) for t, a in parsed.tags if t not in ALLOWED or set(a) - ALLOWED[t]]
    assert unexpected == [], f"markup from the data came alive: {unexpected[:3]}"
    # two scripts: the episode's data and the page's code, the code whole (not swallowed by the data)
    assert [a.get("class") for t, a in parsed.tags if t == "script"] == ["data", None]
    data_text, code = parsed.scripts
    assert "<" not in data_text  # no '<!--', '<script' or '</script' for the HTML tokenizer to act on
    assert code.strip().endswith("show(0);\n}") and "querySelectorAll('.episode')" in code
    (data,) = page_data(page)
    assert json.loads(data_text) == data
    rows = dict(data["cot"][0])
    assert rows["Planning.subtask_reasoning"] == COT and rows['Planning.<b onclick="x()">'] == "-->"
    assert rows["Acting.movement_description"].startswith("up\u2028</script>")
    text = "".join(parsed.text)  # shown as text, as written
    assert EVIL in text and "pick </script><svg onload=alert(2)> &amp; place" in text
    assert [a["alt"] for t, a in parsed.tags if t == "img"] == ["front", EVIL, "wrist"]
