"""Pictures a reader understands without the code: captions, a legend, legible text, consistent colours.

`ervla.annotate.viz` draws on frames; this module labels the result: a caption strip above each tile
("front  t=12"), a legend strip (what each colour and mark means), and a sheet with a title. Text is
sized for the picture's width, so that a sheet stays readable when a viewer fits it to the screen.
Colours of objects come from `colours_for(names)` here: no two objects of one picture share a colour, and
an object keeps its own colour (`colour_of(name)`) in the overlay, the CoT contact sheet and the HTML
viewer unless another object of the picture has it first. `place_labels` puts box labels where they
overlap no other label and stay inside the image.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Mapping, Sequence
from functools import cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

BACKGROUND, FOREGROUND = (24, 24, 24), (240, 240, 240)
# Box colours of seven hues, light enough to read as text on the labels' black plates, none red or cyan
# (the gripper cross, the path dots); CIELAB distance >= 38 from the simulator's scene colours (tan table:
# >= 53, grey floor, brown cabinet, blue basket) and >= 46 from each other. The old palette held a brown on
# the brown cabinet and a pink that the blue car and the table both hashed to.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (255, 0, 255), (0, 255, 0), (255, 140, 0), (64, 160, 255),
    (255, 255, 0), (170, 110, 255), (255, 128, 170),
)  # fmt: skip
GRIPPER_COLOUR = (255, 0, 0)  # the projected gripper point (a cross)
WAYPOINT_COLOUR = (0, 255, 255)  # future gripper path (dots on a white line)


def colour_of(name: str) -> tuple[int, int, int]:
    """An object's own colour (from its name, so the same in every picture)."""
    return PALETTE[zlib.crc32(name.encode("utf-8")) % len(PALETTE)]


def colours_for(names: Iterable[str]) -> dict[str, tuple[int, int, int]]:
    """Colours of the objects of one picture: each its own colour unless a name earlier in alphabetical
    order has it, then the next free one; shared only when there are more objects than colours."""
    out: dict[str, tuple[int, int, int]] = {}
    for name in sorted(set(names)):
        first = zlib.crc32(name.encode("utf-8")) % len(PALETTE)
        free = [PALETTE[(first + k) % len(PALETTE)] for k in range(len(PALETTE))]
        free = [c for c in free if c not in out.values()]
        out[name] = free[0] if free else PALETTE[first]
    return out


Box = tuple[float, float, float, float]


def _overlap(a: Box, b: Box) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return max(0.0, w) * max(0.0, h)


def place_labels(
    boxes: Sequence[Box], sizes: Sequence[tuple[float, float]], width: int, height: int
) -> list[Box]:
    """Where each box's label plate goes: (x0, y0, x1, y1) of a plate of `sizes[i]` (w, h) inside the
    width x height image, overlapping no plate placed before it. First choice is just above the box's left
    corner, then inside its top, below it, the right corners; when all of those collide, the free position
    nearest the box's corner (a plate wider or taller than the image is clamped to it)."""
    placed: list[Box] = []
    for (x0, y0, x1, y1), (w, h) in zip(boxes, sizes, strict=True):
        w, h = min(w, width), min(h, height)

        def clamp(x: float, y: float, w=w, h=h) -> Box:
            x, y = min(max(0.0, x), width - w), min(max(0.0, y), height - h)
            return (x, y, x + w, y + h)

        near = [(x0, y0 - h - 1), (x0 + 1, y0 + 1), (x0, y1 + 1), (x1 - w, y0 - h - 1), (x1 - w, y0 + 1),
                (x1 - w, y1 + 1), (x0 + 1, y1 - h - 1)]  # fmt: skip
        options = [clamp(x, y) for x, y in near]
        free = [o for o in options if not any(_overlap(o, p) > 0 for p in placed)]
        if not free:  # scan the image, nearest the box's top-left corner first
            grid = [clamp(x, y) for y in np.arange(0, height - h + 1, h / 2 + 1)
                    for x in np.arange(0, width - w + 1, 4.0)]  # fmt: skip
            grid.sort(key=lambda o: (o[0] - x0) ** 2 + (o[1] - (y0 - h - 1)) ** 2)
            free = [o for o in grid if not any(_overlap(o, p) > 0 for p in placed)]
        placed.append(free[0] if free else min(options, key=lambda o: sum(_overlap(o, p) for p in placed)))
    return placed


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


def legend(
    width: int,
    objects: Sequence[str],
    size: int | None = None,
    gripper: bool = True,
    colours: Mapping[str, tuple[int, int, int]] | None = None,
) -> np.ndarray:
    """A strip explaining the marks of `ervla.annotate.viz.draw_overlay`: one swatch per object box (in
    `colours`, default `colours_for(objects)`), the gripper cross and the waypoint dots; wrapped onto more
    lines when it is wider than `width`."""
    size = size or text_size_for(width)
    colours = colours or colours_for(objects)
    f, s = font(size), size

    def box(colour):
        return lambda d, x, y: d.rectangle([x, y, x + s, y + s], outline=colour, width=3)

    def cross(d, x, y):
        d.line([x, y + s / 2, x + s, y + s / 2], fill=GRIPPER_COLOUR, width=3)
        d.line([x + s / 2, y, x + s / 2, y + s], fill=GRIPPER_COLOUR, width=3)

    def dot(d, x, y):
        d.ellipse([x + s / 4, y + s / 4, x + 3 * s / 4, y + 3 * s / 4], fill=WAYPOINT_COLOUR)

    items = [(f"box: {n}", box(colours.get(n) or colour_of(n))) for n in objects]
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
    colours: Mapping[str, tuple[int, int, int]] | None = None,
) -> np.ndarray:
    """Tiles (each captioned) in a grid, a title strip on top and the legend at the bottom (`colours`: the
    boxes' colours, default `colours_for(objects)`)."""
    if captions is not None:
        if len(captions) != len(tiles):
            raise ValueError(f"{len(captions)} captions for {len(tiles)} tiles")
        size = max(14, tiles[0].shape[1] // 14)
        tiles = [caption(t, c, size) for t, c in zip(tiles, captions, strict=True)]
    grid = contact_sheet(list(tiles), columns=columns)
    parts = [grid]
    if title:
        parts.insert(0, title_strip(grid.shape[1], title))
    if objects or gripper:
        parts.append(legend(grid.shape[1], objects, gripper=gripper, colours=colours))
    return np.concatenate(parts, axis=0)


def title_strip(width: int, title: str, size: int | None = None) -> np.ndarray:
    """A dark strip `width` px wide with `title` on it, wrapped onto more lines when it is wider."""
    f = font(size or text_size_for(width))
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    lines, line = [], ""
    for word in title.split():
        trial = f"{line} {word}".strip()
        if line and probe.textlength(trial, font=f) > width - 12:
            lines.append(line)
            trial = word
        line = trial
    lines.append(line)
    step = f.size + 6
    strip = Image.new("RGB", (width, step * len(lines) + 8), BACKGROUND)
    d = ImageDraw.Draw(strip)
    for i, text in enumerate(lines):
        d.text((6, 6 + i * step), text, fill=FOREGROUND, font=f)
    return np.asarray(strip)


def corner_label(tile: np.ndarray, text: str, size: int | None = None) -> np.ndarray:
    """`text` on a dark plate in the tile's top-left corner (the tile keeps its size and coordinates)."""
    img = Image.fromarray(np.asarray(tile, dtype=np.uint8))
    d = ImageDraw.Draw(img)
    f = font(size or max(11, img.width // 18))
    d.rectangle([0, 0, d.textlength(text, font=f) + 6, f.size + 5], fill=BACKGROUND)
    d.text((3, 1), text, fill=FOREGROUND, font=f)
    return np.asarray(img)
