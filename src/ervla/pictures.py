"""Pictures a reader understands without the code: captions, a legend, legible text, consistent colours.

`ervla.annotate.viz` draws on frames; this module labels the result: a caption strip above each tile
("front  t=12"), a legend strip (what each colour and mark means), and a sheet with a title. Text is
sized for the picture's width, so that a sheet stays readable when a viewer fits it to the screen.
Colours of objects come from `colour_of(name)` here: the same object has the same colour in the overlay,
the CoT contact sheet and the HTML viewer.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from functools import cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

BACKGROUND, FOREGROUND = (24, 24, 24), (240, 240, 240)
_PALETTE = [
    (255, 215, 0), (0, 200, 255), (255, 80, 160), (120, 255, 120), (255, 140, 0), (180, 120, 255),
    (255, 255, 255), (0, 255, 170), (150, 90, 40), (160, 200, 255), (200, 255, 60), (255, 110, 90),
]  # fmt: skip
GRIPPER_COLOUR = (255, 0, 0)  # the projected gripper point (a cross)
WAYPOINT_COLOUR = (0, 255, 255)  # future gripper path (dots on a white line)


def colour_of(name: str) -> tuple[int, int, int]:
    """One colour per object name, the same in every picture (overlay, CoT sheet, `ervla view`)."""
    return _PALETTE[zlib.crc32(name.encode("utf-8")) % len(_PALETTE)]


def contact_sheet(tiles: Sequence[np.ndarray], columns: int) -> np.ndarray:
    """Equal-size (H, W, 3) tiles -> one grid image, row-major, padded with black."""
    if not tiles:
        raise ValueError("contact_sheet needs at least one tile")
    H, W, _ = tiles[0].shape
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * H, columns * W, 3), dtype=np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * H : (r + 1) * H, c * W : (c + 1) * W] = t
    return sheet


# ============================================================================ annotated frames (ECoT) =====


@cache
def font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """A scalable font (Pillow's bundled one) of `size` pixels."""
    return ImageFont.load_default(size=max(8, int(size)))


def text_size_for(width: int) -> int:
    """A font size that stays legible when an image `width` px wide is shown ~1200 px wide."""
    return max(14, round(width / 80))


def caption(tile: np.ndarray, text: str, size: int | None = None) -> np.ndarray:
    """tile (H, W, 3) -> (H + strip, W, 3) with `text` on a dark strip above it."""
    w = tile.shape[1]
    size = size or max(14, w // 16)
    strip = Image.new("RGB", (w, size + 8), BACKGROUND)
    ImageDraw.Draw(strip).text((4, 3), text, fill=FOREGROUND, font=font(size))
    return np.concatenate([np.asarray(strip), np.asarray(tile, dtype=np.uint8)], axis=0)


def legend(width: int, objects: Sequence[str], size: int | None = None, gripper: bool = True) -> np.ndarray:
    """A strip explaining the marks of `ervla.annotate.viz.draw_overlay`: one swatch per object box, the
    gripper cross and the waypoint dots; wrapped onto more lines when it is wider than `width`."""
    size = size or text_size_for(width)
    f, s = font(size), size

    def box(colour):
        return lambda d, x, y: d.rectangle([x, y, x + s, y + s], outline=colour, width=3)

    def cross(d, x, y):
        d.line([x, y + s / 2, x + s, y + s / 2], fill=GRIPPER_COLOUR, width=3)
        d.line([x + s / 2, y, x + s / 2, y + s], fill=GRIPPER_COLOUR, width=3)

    def dot(d, x, y):
        d.ellipse([x + s / 4, y + s / 4, x + 3 * s / 4, y + 3 * s / 4], fill=WAYPOINT_COLOUR)

    items = [(f"box: {n}", box(colour_of(n))) for n in objects]
    if gripper:
        items += [("gripper point (projected)", cross), ("future gripper path", dot)]
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    widths = [s + 6 + int(probe.textlength(label, font=f)) + 2 * s for label, _ in items]
    rows, x = [[]], 6
    for item, w in zip(items, widths, strict=True):
        if x + w > width and rows[-1]:
            rows.append([])
            x = 6
        rows[-1].append((item, x))
        x += w
    line = s + 12
    img = Image.new("RGB", (width, line * len(rows)), BACKGROUND)
    d = ImageDraw.Draw(img)
    for r, row in enumerate(rows):
        y = r * line + 6
        for (label, mark), x in row:
            mark(d, x, y)
            d.text((x + s + 6, y - 1), label, fill=FOREGROUND, font=f)
    return np.asarray(img)


def sheet(
    tiles: Sequence[np.ndarray],
    columns: int,
    captions: Sequence[str] | None = None,
    title: str | None = None,
    objects: Sequence[str] = (),
    gripper: bool = True,
) -> np.ndarray:
    """Tiles (each captioned) in a grid, a title strip on top and the legend at the bottom."""
    if captions is not None:
        if len(captions) != len(tiles):
            raise ValueError(f"{len(captions)} captions for {len(tiles)} tiles")
        size = max(14, tiles[0].shape[1] // 14)
        tiles = [caption(t, c, size) for t, c in zip(tiles, captions, strict=True)]
    grid = contact_sheet(list(tiles), columns=columns)
    parts = [grid]
    if title:
        strip = Image.new("RGB", (grid.shape[1], text_size_for(grid.shape[1]) + 14), BACKGROUND)
        ImageDraw.Draw(strip).text((6, 6), title, fill=FOREGROUND, font=font(text_size_for(grid.shape[1])))
        parts.insert(0, np.asarray(strip))
    if objects or gripper:
        parts.append(legend(grid.shape[1], objects, gripper=gripper))
    return np.concatenate(parts, axis=0)


def corner_label(tile: np.ndarray, text: str, size: int | None = None) -> np.ndarray:
    """`text` on a dark plate in the tile's top-left corner (the tile keeps its size and coordinates)."""
    img = Image.fromarray(np.asarray(tile, dtype=np.uint8))
    d = ImageDraw.Draw(img)
    f = font(size or max(11, img.width // 18))
    d.rectangle([0, 0, d.textlength(text, font=f) + 6, f.size + 5], fill=BACKGROUND)
    d.text((3, 1), text, fill=FOREGROUND, font=f)
    return np.asarray(img)
