"""`ervla sim vqa`: simulator scenes -> embodied grounding VQA (where is each object, per camera).

Why: a behaviour-cloning corpus shows each object layout once per demonstration, so 100 demonstrations
teach a vision tower trained from scratch where an object is from only 100 distinct placements. A scene
costs one reset and one render (no expert rollout), so thousands of placements are cheap, and the paper's
thesis is that grounding supervision makes the policy look at its images. The records use the LLaVA layout
of `ervla.data.vqa` (action-free samples trained with the VLM loss only), with the same question wording
and 0-1000 box grid as the ECoT-derived VQA (`ervla corpus vqa`), so both kinds of grounding agree.

Scene i uses episode seed `seed + i` of the selected tasks (task i mod number of tasks), the same sampling
as `ervla sim generate` at that seed, so keep the seed range of VQA scenes away from the demonstrations'
and the evaluation's seeds (the default 200,000 is far from both). Boxes come from the renderer's
segmentation masks (exact, occlusion-aware); objects with fewer than `min_pixels` visible pixels in a view
are left out of that view's questions.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ervla.data.vqa import VQA_FILE, VQA_META_FILE, box_question, write_record
from ervla.io_utils import atomic_directory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneVqaArgs:
    """Render object layouts of simulator tasks and write object-box questions as a VQA corpus."""

    tasks: str = "clearing/basic"  # task ids / "<family>/<tier>" joined by ","
    scenes: int = 1000  # number of scenes (one record each)
    seed: int = 200_000  # episode seed of scene 0 (far from demonstration and evaluation seeds)
    out: Path = Path("runs/sim/vqa")  # output folder (vqa.json + images/)
    layout_spread: float = 1.0  # object placement as in `sim generate`: 0 fixed layout, 1 fully random
    views: tuple[str, ...] = ("front", "wrist")  # cameras rendered (and asked about) per scene
    image_size: tuple[int, int] = (128, 128)  # (H, W) of every camera
    perturbations: str = ""  # e.g. "robot_init=0.1" (the robot's start pose changes what the wrist sees)
    min_pixels: int = 4  # an object shows in a view's questions only with at least this many pixels
    jpeg_quality: int = 90  # JPEG quality of the stored frames
    overwrite: bool = False  # replace an existing output folder


def grid_box(box: np.ndarray, height: int, width: int) -> list[int]:
    """(4,) xyxy pixel box -> [x1, y1, x2, y2] on the 0-1000 grid (x by the width, y by the height)."""
    scale = np.array([width, height, width, height], np.float64)
    grid = np.clip(np.asarray(box, np.float64) / scale * 1000.0, 0.0, 1000.0)
    return [int(v) for v in np.rint(grid)]


def scene_questions(
    segmentation: dict[str, np.ndarray], entity_names: list[str], objects: set[str], min_pixels: int
) -> list[tuple[str, str]]:
    """Per-view entity-id masks -> [(question, "[x1, y1, x2, y2]")] for every movable object visible."""
    from ervla.annotate.ground import display_name
    from ervla.envs.tabletop.render import boxes_from_mask

    qa = []
    for view, seg in segmentation.items():
        H, W = seg.shape
        boxes = boxes_from_mask(seg, len(entity_names))
        counts = np.bincount(seg.ravel().clip(0), minlength=len(entity_names) + 1)
        for j, name in enumerate(entity_names):
            if name not in objects or counts[j + 1] < min_pixels or not np.isfinite(boxes[j]).all():
                continue
            box = "[" + ", ".join(map(str, grid_box(boxes[j], H, W))) + "]"
            qa.append((box_question(display_name(name), view), box))
    return qa


def build_scene_vqa(args: SceneVqaArgs) -> dict[str, int]:
    """Write `args.scenes` records (images of every view + their box questions) to `args.out`, whole and
    atomically. Returns counts {"scenes", "records", "samples", "empty"} (empty: scenes where no object
    was visible enough to ask about; they are not written)."""
    from ervla.envs.tabletop.env import EnvConfig, TabletopEnv
    from ervla.envs.tabletop.perturb import Perturbations
    from ervla.progress import progress_bar

    if args.scenes < 1:
        raise ValueError(f"scenes={args.scenes}; use >= 1")
    if not args.views:
        raise ValueError("views is empty; name at least one camera, e.g. --views front wrist")
    views = tuple(args.views)
    cfg = EnvConfig(args.image_size, views, segmentation=True, layout_spread=args.layout_spread)
    env = TabletopEnv(args.tasks, perturbations=Perturbations.parse(args.perturbations), config=cfg)
    counts = {"scenes": 0, "records": 0, "samples": 0, "empty": 0}
    records = []
    try:
        with atomic_directory(args.out, overwrite=args.overwrite) as tmp:
            (tmp / "images").mkdir()
            for i in progress_bar(range(args.scenes), desc=f"vqa scenes {args.tasks}", unit="scene"):
                obs, _ = env.reset(seed=args.seed + i)
                w = env.world
                names, objects = list(w.entity_names), set(w.objects)
                qa = scene_questions(obs["segmentation"], names, objects, args.min_pixels)
                counts["scenes"] += 1
                if not qa:
                    counts["empty"] += 1
                    continue
                records.append(write_record(tmp, f"{i:07d}", obs["images"], views, qa, args.jpeg_quality))
                counts["records"] += 1
                counts["samples"] += len(qa)
            if not records:
                raise ValueError(
                    f"no object was visible in any of {args.scenes} scenes of {args.tasks!r} in views "
                    f"{list(args.views)}; check the views or lower min_pixels={args.min_pixels}"
                )
            (tmp / VQA_FILE).write_text(json.dumps(records))
            meta = {"name": f"scene-vqa-{args.tasks}", "source": "ervla sim vqa", "tasks": args.tasks,
                    "seed": args.seed, "layout_spread": args.layout_spread, **counts}  # fmt: skip
            (tmp / VQA_META_FILE).write_text(json.dumps(meta, indent=2))
    finally:
        env.close()
    log.info("scene VQA: %d records, %d questions (%d empty scenes) -> %s", counts["records"],
             counts["samples"], counts["empty"], args.out)  # fmt: skip
    return counts
