"""Pictures explain themselves: captions, a legend that fits, legible text, one colour per object."""

from __future__ import annotations

import re

import numpy as np

from ervla.annotate.viz import draw_overlay, render_frame
from ervla.viz.pictures import (
    GRIPPER_COLOUR,
    caption,
    colour_of,
    corner_label,
    font,
    legend,
    sheet,
    text_size_for,
)


def test_an_object_has_one_colour_whatever_else_is_in_the_picture():
    frame = np.zeros((40, 40, 3), np.uint8)
    box = [10.0, 10.0, 30.0, 30.0]
    # the same object listed first or second (overlay vs CoT sheet order) is drawn in the same colour
    a = draw_overlay(frame, {"basket": box}, labels=False)
    b = draw_overlay(frame, {"table": [0.0, 0.0, 5.0, 5.0], "basket": box}, labels=False)
    assert tuple(a[10, 20]) == tuple(b[10, 20]) == colour_of("basket")
    assert colour_of("basket") == colour_of("basket") and colour_of("basket") != GRIPPER_COLOUR


def test_legend_names_every_mark_and_wraps_to_its_width():
    names = [f"object number {i}" for i in range(12)]
    strip = legend(400, names, size=14)
    assert strip.shape[1] == 400 and strip.shape[0] >= 3 * (14 + 12)  # several lines, nothing cut off
    assert legend(2000, ["basket"], size=14).shape[0] == 14 + 12  # one line when it fits
    swatch = legend(600, ["basket"], size=14)[6:20, 6:20].reshape(-1, 3)
    assert (swatch == colour_of("basket")).all(-1).any()  # the swatch has the box colour


def test_captions_and_corner_labels():
    tile = np.full((64, 96, 3), 90, np.uint8)
    assert caption(tile, "front  t=3", size=14).shape == (64 + 22, 96, 3)
    labelled = corner_label(tile, "wrist")
    assert labelled.shape == tile.shape and (labelled[:8, :20] != 90).any() and (labelled[40:] == 90).all()
    out = sheet([tile] * 4, columns=2, captions=["a", "b", "c", "d"], title="episode 0", objects=["basket"])
    assert out.shape[1] == 192 and out.shape[0] > 2 * (64 + 22)


def test_text_is_sized_for_the_picture():
    assert text_size_for(2304) >= 28 and text_size_for(300) == 14
    assert font(28).size == 28
    frame = np.full((128, 128, 3), 100, np.uint8)
    ecot = {"Planning": {"plan": [{"id": 1, "subtask": "reach"}], "subtask_name": "reach"},
            "Acting": {"movement_description": "move up 2 cm"}}  # fmt: skip
    big = render_frame({"front": frame, "side": frame, "wrist": frame}, ecot, 0, scale=3)
    small = render_frame({"front": frame}, ecot, 0, scale=1)
    # the caption panel's lines grow with the sheet: text stays readable when it is fitted to a screen
    assert (big.shape[0] - 3 * 128) / big.shape[1] > 0.05 and small.shape[0] > 128


# ============================================================ colours and labels (issue 29 item 9) =====

SCENE = (
    "basket",
    "blue toy car",
    "cabinet",
    "gripper",
    "lower drawer",
    "table",
    "upper drawer",
)  # the demo's


def test_no_two_objects_of_a_picture_share_a_colour():
    """The blue toy car and the table were both pink (their names hashed to one colour)."""
    from ervla.viz.pictures import PALETTE, colours_for

    colours = colours_for(SCENE)
    assert len(set(colours.values())) == len(SCENE)
    assert colours_for(reversed(SCENE)) == colours  # the same whatever the order they come in
    frame = np.zeros((40, 80, 3), np.uint8)
    both = draw_overlay(frame, {"blue toy car": [5.0, 5.0, 30.0, 30.0], "table": [40.0, 5.0, 75.0, 30.0]},
                        labels=False)  # fmt: skip
    assert tuple(both[20, 5]) != tuple(both[20, 40])
    assert len(colours_for(f"object {i}" for i in range(len(PALETTE)))) == len(PALETTE)


def test_box_colours_stand_out_from_the_table_and_the_marks():
    from ervla.viz.pictures import PALETTE, WAYPOINT_COLOUR

    table, cabinet = np.array([182, 151, 112]), np.array([92, 69, 48])  # the simulator's tan and brown
    for c in map(np.array, PALETTE):
        assert np.linalg.norm(c - table) > 90 and np.linalg.norm(c - cabinet) > 150, c
        assert np.linalg.norm(c - GRIPPER_COLOUR) > 90 and np.linalg.norm(c - WAYPOINT_COLOUR) > 90, c
        assert c.max() >= 200  # readable as text on the labels' black plates
    pairs = [(a, b) for i, a in enumerate(PALETTE) for b in PALETTE[i + 1 :]]
    assert min(np.linalg.norm(np.subtract(a, b)) for a, b in pairs) > 90


def _disjoint(rects) -> bool:
    return all(
        min(a[2], b[2]) <= max(a[0], b[0]) or min(a[3], b[3]) <= max(a[1], b[1])
        for i, a in enumerate(rects)
        for b in rects[i + 1 :]
    )


def test_label_plates_overlap_no_other_and_stay_inside_the_image():
    from ervla.viz.pictures import place_labels

    rng = np.random.default_rng(0)
    for _ in range(200):
        W, H = 384, 384
        n = int(rng.integers(2, 9))
        x0, y0 = rng.uniform(-20, W, n), rng.uniform(-20, H, n)
        boxes = [
            (x, y, x + rng.uniform(5, 120), y + rng.uniform(5, 120)) for x, y in zip(x0, y0, strict=True)
        ]
        sizes = [(rng.uniform(20, 110), 14.0) for _ in boxes]
        plates = place_labels(boxes, sizes, W, H)
        assert all(p[0] >= 0 and p[1] >= 0 and p[2] <= W and p[3] <= H for p in plates)
        assert [(round(p[2] - p[0], 6), p[3] - p[1]) for p in plates] == [(round(w, 6), h) for w, h in sizes]
        assert _disjoint(plates)
    # free room: the label sits just above its box's left corner
    assert place_labels([(50, 50, 90, 90)], [(30, 10)], 200, 200) == [(50, 39, 80, 49)]


def test_two_boxes_with_one_corner_both_keep_a_readable_label():
    """'upper drawer' and 'lower drawer' start at one corner: the second label covered the first."""
    from ervla.viz.pictures import colours_for

    frame = np.full((60, 120, 3), 90, np.uint8)
    boxes = {"cup": [20.0, 20.0, 40.0, 40.0], "a much longer name": [20.0, 20.0, 110.0, 55.0]}
    colours = colours_for(boxes)
    plain = draw_overlay(frame, boxes, labels=False, scale=2, colours=colours)
    labelled = draw_overlay(frame, boxes, labels=True, scale=2, colours=colours)
    for name in boxes:
        near = np.abs(labelled.astype(int) - colours[name]).max(-1) < 60  # anti-aliased letters too
        text = near & (np.abs(plain.astype(int) - colours[name]).max(-1) >= 60)
        assert text.sum() > 10, name  # its own letters are on the picture


def test_the_annotation_sheet_has_a_title_and_plain_words(tmp_path, monkeypatch):
    import PIL.ImageDraw

    from ervla.annotate.runner import annotate_dataset
    from ervla.annotate.viz import write_episode_pictures
    from ervla.data.lerobot import write_lerobot_dataset
    from ervla.data.synthetic import make_episode

    root = write_lerobot_dataset([make_episode(seed=0, length=12, image_size=(32, 48), episode_id="0")],
                                 tmp_path / "ds", progress=False)  # fmt: skip
    assert annotate_dataset(root, workers=1, progress=False).annotated == 1
    written: list[str] = []
    real = PIL.ImageDraw.ImageDraw.text
    monkeypatch.setattr(
        PIL.ImageDraw.ImageDraw,
        "text",
        lambda s, xy, t, *a, **k: (written.append(t), real(s, xy, t, *a, **k))[1],
    )
    write_episode_pictures(root, episodes=(0,), mp4=False, out=tmp_path / "viz")
    text = " ".join(written)
    assert "episode 0: " in text and "Embodied-CoT annotation, 12 of 12 frames" in text
    assert "+boxes" not in text and "(ends" not in text
    assert re.search(r"subtask \d+ of \d+: .* \(until t=\d+\)", text)
    assert "boxes detected in this frame" in text
