"""Dense labels of the LM-input image tokens, and the training-only head that reads them (`vlm pretrain
--aux-weight`).

Why: the vision probe (`ervla.vlm.probe`, docs/results/knowledge.md) found object colour and identity in the
pixels and partly in the vision tower's output, but not after the merger (the LM's input), where the LM
loss alone never asked for them: the answer tokens are too few and too indirect a signal. This module puts
a dense signal there: every image token as the LM receives it (`hidden_states[0]` at the image positions,
the merger's output) goes through a linear head to the colour and the identity of the object that owns
the token's pixels in the simulator's segmentation ("background" where none does), cross-entropy. The
gradient of that loss reaches the merger and the vision tower and no LM layer (nothing of the LM lies
between the tokens and the head); the head is not part of the VLM, so the saved backbone is the same
architecture ERVLA loads.

Labels are exact: a training scene is re-rendered from its split, index and the corpus's data config
(`ervla.vlm.segmentation.render_labelled`, the owner maps the probe reads), and a token's owner is the
object owning most of its merged window's pixels (`ervla.vlm.segmentation.cell_owners`, at least
`min_pixels`). The owner maps of a corpus are rendered once and cached beside the corpora
(`train_owners.npz`, keyed by the corpus's data config and its scenes): ~0.5 s of CPU a scene (the
corpus's own render: 0.33 s), once per output folder.
"""

from __future__ import annotations

import io
import json
import logging
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ervla.envs.tabletop.catalog import CATALOG, COLORS

log = logging.getLogger(__name__)

BACKGROUND = "background"  # the class of a token no object owns
COLOUR_CLASSES = (BACKGROUND, *COLORS)
IDENTITY_CLASSES = (BACKGROUND, *sorted({k.name for k in CATALOG.values()}))
OWNERS_FILE = "train_owners.npz"  # the owner-map cache, beside the corpora
OWNERS_FORMAT = 2  # of the cache's key: a cache of another format is rendered afresh


@dataclass
class SceneOwners:
    """Which object owns each pixel of a scene's views, and the objects' catalog kinds."""

    owners: dict[str, np.ndarray]  # view -> (H, W) int16 object index, -1 = no object
    kinds: tuple[str, ...]  # catalog key of each object by object index ("toy_car/blue")


def scene_config_from(data: dict[str, Any]) -> Any:
    """The SceneConfig of a knowledge corpus's meta "data" entry (JSON lists back to tuples)."""
    from ervla.vlm.scenes import SceneConfig

    return SceneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data["scene"].items()})


def scene_index(record_id: str, split: str) -> int:
    """The scene index of a knowledge record id ("train000123" -> 123)."""
    m = re.fullmatch(rf"{re.escape(split)}(\d+)", record_id)
    if m is None:
        raise ValueError(f"record id {record_id!r} is not a {split!r} knowledge record (<split><index>)")
    return int(m.group(1))


def _knowledge_meta(corpus: Any) -> dict[str, Any]:
    from ervla.vlm.corpus import KNOWLEDGE_FORMAT

    meta = corpus.meta
    if meta.get("format") != KNOWLEDGE_FORMAT or "data" not in meta:
        raise ValueError(
            f"{corpus.url} is not a knowledge corpus rendered by `ervla vlm pretrain` (no {KNOWLEDGE_FORMAT} "
            "meta): the token labels need its scenes' segmentation; use --aux-weight 0 for your own VQA data"
        )
    return meta


def corpus_owners(corpus: Any, cache: Path) -> dict[int, SceneOwners]:
    """Owner maps of every scene a knowledge corpus's records show, {scene index: SceneOwners}; read from
    `cache` when it holds this corpus's scenes, else rendered (every view of the corpus's data config) and
    written there atomically."""
    from ervla.io_utils import atomic_write_bytes
    from ervla.vlm.segmentation import render_labelled

    meta = _knowledge_meta(corpus)
    split, data = meta["split"], meta["data"]
    indices = sorted(
        scene_index(corpus.record(r, images=False)["id"], split) for r in range(corpus.num_records)
    )
    key = {"format": OWNERS_FORMAT, "split": split, "data": data, "indices": indices}
    if cache.is_file():
        with np.load(cache) as z:
            stored = json.loads(str(z["meta"]))
            if stored["key"] == key:
                views, maps = stored["views"], z["owners"]  # each z[...] decompresses the whole array
                return {
                    i: SceneOwners({v: maps[k, j].copy() for j, v in enumerate(views)}, tuple(kinds))
                    for k, (i, kinds) in enumerate(zip(indices, stored["kinds"], strict=True))
                }
        log.info("%s holds the owner maps of other scenes; rendering afresh", cache)
    cfg, t0 = scene_config_from(data), time.perf_counter()
    out: dict[int, SceneOwners] = {}
    for k, i in enumerate(indices):
        ls = render_labelled(split, i, int(data["seed"]), cfg)
        out[i] = SceneOwners(ls.owners, tuple(o.kind.key for o in ls.scene.objects))
        if (k + 1) % 200 == 0:
            log.info("token labels: rendered %d/%d scenes (%.2f s each)", k + 1, len(indices),
                     (time.perf_counter() - t0) / (k + 1))  # fmt: skip
    views = list(cfg.views)
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        owners=np.stack([[out[i].owners[v] for v in views] for i in indices]),
        meta=np.array(
            json.dumps({"key": key, "views": views, "kinds": [list(out[i].kinds) for i in indices]})
        ),
    )
    atomic_write_bytes(cache, buf.getvalue())
    log.info(
        "token labels: %d scenes in %.1f min -> %s", len(indices), (time.perf_counter() - t0) / 60, cache
    )
    return out


def token_labels(
    scenes: Sequence[SceneOwners],
    views: Sequence[Sequence[str]],
    grids: Sequence[tuple[int, int]],
    min_pixels: int,
) -> tuple[Tensor, Tensor]:
    """(colour, identity) class ids of every LM image token of a batch, in the batch's image-token order:
    record by record, view by view, each view's tokens in raster order of its (gh, gw) token grid
    (`grids`, one per view of every record in that order)."""
    from ervla.vlm.segmentation import cell_owners

    colour, ident = [], []
    g = iter(grids)
    for s, vs in zip(scenes, views, strict=True):
        for v in vs:
            for k in cell_owners(s.owners[v], next(g), min_pixels):
                kind = CATALOG[s.kinds[k]] if k >= 0 else None
                colour.append(COLOUR_CLASSES.index(kind.color) if kind else 0)
                ident.append(IDENTITY_CLASSES.index(kind.name) if kind else 0)
    return torch.tensor(colour), torch.tensor(ident)


def batch_grids(batch: dict[str, Tensor], merge: int) -> list[tuple[int, int]]:
    """(gh, gw) LM image tokens of every image of a collated batch, in image order."""
    return [(int(t[1]) // merge, int(t[2]) // merge) for t in batch["image_grid_thw"]]


def lm_image_tokens(hidden_states: Sequence[Tensor], input_ids: Tensor, image_token_id: int) -> Tensor:
    """(N, D) the LM's input at every image position (the merger's output), in batch then sequence order."""
    return hidden_states[0][input_ids == image_token_id]


class TokenHead(torch.nn.Module):
    """Linear readouts of an image token's owner: its colour and its identity (training only)."""

    def __init__(self, width: int, balanced: bool = True) -> None:
        super().__init__()
        self.balanced = balanced  # background and object tokens weigh alike (else every token alike)
        self.colour = torch.nn.Linear(width, len(COLOUR_CLASSES))
        self.identity = torch.nn.Linear(width, len(IDENTITY_CLASSES))

    def loss(self, tokens: Tensor, colour: Tensor, identity: Tensor) -> tuple[Tensor, dict[str, float]]:
        """Mean of the two cross-entropies, and the head's accuracies on the occupied tokens (a diagnostic:
        background is the majority). Balanced: the mean over the object tokens and the mean over the
        background tokens weigh half each (where ~4 of 5 tokens are background, a head trained on every
        token alike learned to answer "background": 0.13 colour accuracy on objects after 120 steps)."""
        if len(tokens) != len(colour) or len(colour) != len(identity):
            raise ValueError(f"{len(tokens)} image tokens but {len(colour)} / {len(identity)} labels")
        lc, li = self.colour(tokens.float()), self.identity(tokens.float())
        occ = identity > 0
        if self.balanced and occ.any() and not occ.all():
            ce = 0.5 * (
                F.cross_entropy(lc, colour, reduction="none")
                + F.cross_entropy(li, identity, reduction="none")
            )
            loss = 0.5 * (ce[occ].mean() + ce[~occ].mean())
        else:
            loss = 0.5 * (F.cross_entropy(lc, colour) + F.cross_entropy(li, identity))
        with torch.no_grad():
            stats = {
                "colour_acc": float((lc.argmax(-1) == colour)[occ].float().mean())
                if occ.any()
                else float("nan"),
                "identity_acc": float((li.argmax(-1) == identity)[occ].float().mean())
                if occ.any()
                else float("nan"),
            }
        return loss, stats
