"""Pictures explain themselves: captions, a legend that fits, legible text, one colour per object."""

from __future__ import annotations

import numpy as np

from ervla.annotate.viz import draw_overlay, render_frame
from ervla.pictures import (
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
