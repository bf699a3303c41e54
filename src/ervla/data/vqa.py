"""Auxiliary vision-language data: action-free samples (images + conversation) mixed into training.

The paper mixes general and embodied VQA into pre-training. A VQA corpus is the LLaVA layout users already
have -- a JSON list of records plus their image files -- in a folder (or the JSON file itself):

    <folder>/vqa.json      [{"id": "0001",
                             "image": "images/0001.jpg"            (one image, or a list of paths),
                             "views": ["front", "side"],           (optional: names of the images; default
                                                                    "image" / "image0", "image1", ...)
                             "conversations": [{"from": "human", "value": "<image>\\nWhat is on the table?"},
                                               {"from": "gpt",   "value": "a red block and a green bowl"},
                                               ...more human / gpt turns]}, ...]
    <folder>/images/...    image paths are relative to the JSON's folder ("image_folder" in vqa_meta.json
                           overrides), any format PIL reads
    <folder>/vqa_meta.json optional {"name": ..., "image_folder": ...}

A record's conversation alternates human / gpt turns ("user" / "assistant" are accepted too); `<image>`
placeholders are dropped (the prompt places every image before the text). Each gpt turn is one training
sample: the question is the human turn, preceded by the earlier turns of the record as context lines, and
the answer is the target. Use it as any corpus: `CorpusEntry("vqa", "path/to/folder", weight)`; the
mixture sampler draws it by weight and the token packer packs its samples with the action samples.

How a VQA sample trains (`build_vqa_sample`): the ERVLA prompt with the question where the instruction
goes, `/cot`, and the answer in the assistant's `<cot>...</cot>` span, which is what the LM loss is taken
on (the VLM loss only). It has no state and no action: zero state/actions and an all-False action_mask, so
the flow, choice and score losses skip it (they average over real action entries / real samples) and no
gradient reaches the DiT or the choice head from it. Validation measures the action corpora (a VQA sample
in a validation mixture carries no action and no /no_cot target).

`build_ecot_vqa` turns our ECoT-annotated training corpora into embodied VQA in this layout (visible
objects, object boxes, the next subtask, the gripper position; coordinates on the annotator's 0-1000 grid),
so an auxiliary mixture runs offline.
"""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import fsspec
import numpy as np
from PIL import Image

from ervla.data.images import draw_augment
from ervla.data.shards import Corpus
from ervla.io_utils import atomic_directory

logger = logging.getLogger(__name__)

VQA_FILE, VQA_META_FILE = "vqa.json", "vqa_meta.json"
KIND = "vqa"  # Corpus.kind of the action corpora is "actions"
_HUMAN, _GPT = ("human", "user"), ("gpt", "assistant")
# optional per-record lists, one entry per answer, that `VqaCorpus.record` passes through (knowledge corpora
# of `ervla.vlm` store the question type and the number of plausible answers)
RECORD_EXTRAS = ("types", "options")


def is_vqa_corpus(url: str | Path) -> bool:
    """A LLaVA-style VQA JSON file, or a folder holding vqa.json."""
    fs, root = fsspec.core.url_to_fs(str(url))
    if root.endswith(".json"):
        return fs.isfile(root)
    return fs.isfile(f"{root}/{VQA_FILE}")


def _turns(rec: Any, where: str) -> list[tuple[str, str]]:
    """Record -> [(question, answer)] of its human/gpt pairs, <image> placeholders dropped."""
    conv = rec.get("conversations") if isinstance(rec, Mapping) else None
    if not isinstance(conv, list) or not conv:
        raise ValueError(f"{where}: 'conversations' must be a non-empty list of {{from, value}} turns")
    pairs, question = [], None
    for k, turn in enumerate(conv):
        if not isinstance(turn, Mapping) or not isinstance(turn.get("value"), str):
            raise ValueError(f"{where}: conversations[{k}] must be {{'from': ..., 'value': str}}")
        who, text = str(turn.get("from", "")).lower(), turn["value"].replace("<image>", "").strip()
        if who in _HUMAN:
            question = text if question is None else f"{question}\n{text}"
        elif who in _GPT:
            if question is None:
                raise ValueError(f"{where}: conversations[{k}] is an answer with no question before it")
            pairs.append((question, text))
            question = None
        else:
            raise ValueError(f"{where}: conversations[{k}].from is {who!r}; use 'human' or 'gpt'")
    if not pairs:
        raise ValueError(f"{where}: the conversation has no answer (gpt) turn")
    return pairs


class VqaCorpus:
    """A LLaVA-style VQA folder as a corpus: `len` samples (one per answer), `vqa_sample(i)` decoded."""

    kind = KIND

    def __init__(self, url: str | Path):
        self.url = str(url)  # the folder (holding vqa.json) or the JSON file; path or fsspec URL
        self._fs, path = fsspec.core.url_to_fs(self.url)
        json_path = path if path.endswith(".json") else f"{path}/{VQA_FILE}"
        if not self._fs.isfile(json_path):
            raise FileNotFoundError(
                f"{self.url} has no {VQA_FILE}; a VQA corpus is a LLaVA-style JSON list of records with "
                "'image' and 'conversations' (see ervla.data.vqa), or build one with build_ecot_vqa"
            )
        folder = json_path.rsplit("/", 1)[0] if "/" in json_path else "."
        meta: dict[str, Any] = {}
        if self._fs.isfile(f"{folder}/{VQA_META_FILE}"):
            with self._fs.open(f"{folder}/{VQA_META_FILE}", "r") as f:
                meta = json.load(f)
        self.meta = meta  # vqa_meta.json (name, image_folder, provenance), {} when absent
        self._images_root = f"{folder}/{meta['image_folder']}" if meta.get("image_folder") else folder
        with self._fs.open(json_path, "r") as f:
            records = json.load(f)
        if not isinstance(records, list) or not records:
            raise ValueError(f"{json_path}: expected a non-empty JSON list of records")
        self._records: list[tuple[str, list[str], list[str]]] = []  # (id, image paths, view names)
        self._samples: list[tuple[int, str, str]] = []  # (record, question with context, answer)
        self._record_qa: list[list[tuple[str, str]]] = []  # per record: its (question, answer) turns
        self._record_extra: list[dict[str, Any]] = []  # per record: its RECORD_EXTRAS entries, as stored
        for r, rec in enumerate(records):
            rid = str(rec.get("id", r)) if isinstance(rec, Mapping) else str(r)
            where = f"{json_path} record {rid!r}"
            self._records.append((rid, *self._images_of(rec, where)))
            pairs = _turns(rec, where)
            self._record_qa.append(pairs)
            self._record_extra.append({k: rec[k] for k in RECORD_EXTRAS if k in rec})
            context: list[str] = []
            for q, a in pairs:
                self._samples.append((r, "\n".join([*context, q]), a))
                context += [q, a]
        self.name = str(meta.get("name") or Path(folder).name)  # label in logs and sources

    @staticmethod
    def _images_of(rec: Mapping[str, Any], where: str) -> tuple[list[str], list[str]]:
        img = rec.get("image")
        paths = [img] if isinstance(img, str) else img
        if not isinstance(paths, list) or not paths or not all(isinstance(p, str) for p in paths):
            raise ValueError(f"{where}: 'image' must be a path or a non-empty list of paths (action-free "
                             "samples still need at least one image)")  # fmt: skip
        views = rec.get("views") or (
            ["image"] if len(paths) == 1 else [f"image{k}" for k in range(len(paths))]
        )
        if len(views) != len(paths) or len(set(views)) != len(views):
            raise ValueError(f"{where}: 'views' {views} must name each of its {len(paths)} images once")
        return list(paths), [str(v) for v in views]

    def __len__(self) -> int:
        return len(self._samples)

    def __getstate__(self) -> dict[str, Any]:  # data-loader workers reopen the filesystem
        return dict(self.__dict__)

    def sample_rows(self, cfg: Any = None) -> np.ndarray:
        """Every sample may be drawn (there is no chunk horizon)."""
        return np.arange(len(self._samples), dtype=np.int64)

    def vqa_sample(self, i: int) -> dict[str, Any]:
        """Sample i -> {"images": {view: (H, W, 3) uint8} in record order, "question", "answer", "id"}."""
        if not 0 <= i < len(self._samples):
            raise IndexError(f"sample {i} is outside VQA corpus {self.name!r} of {len(self)} samples")
        r, question, answer = self._samples[i]
        return {"images": self._read_images(r), "question": question, "answer": answer,
                "id": self._records[r][0]}  # fmt: skip

    @property
    def num_records(self) -> int:
        """Records (image sets) in the corpus; `len` counts answers."""
        return len(self._records)

    def record(self, r: int, images: bool = True) -> dict[str, Any]:
        """Record r whole -> {"id", "views", "qa": [(question, answer)] in conversation order, "images":
        {view: (H, W, 3) uint8} (omitted with images=False), and any RECORD_EXTRAS it stores}."""
        if not 0 <= r < len(self._records):
            raise IndexError(
                f"record {r} is outside VQA corpus {self.name!r} of {len(self._records)} records"
            )
        rid, _, views = self._records[r]
        out = {"id": rid, "views": list(views), "qa": list(self._record_qa[r]), **self._record_extra[r]}
        if images:
            out["images"] = self._read_images(r)
        return out

    def _read_images(self, r: int) -> dict[str, np.ndarray]:
        rid, paths, views = self._records[r]
        images = {}
        for view, p in zip(views, paths, strict=True):
            full = p if "://" in p or p.startswith("/") else f"{self._images_root}/{p}"
            try:
                with self._fs.open(full, "rb") as f:
                    images[view] = np.asarray(Image.open(io.BytesIO(f.read())).convert("RGB"))
            except (OSError, ValueError) as e:
                msg = f"VQA corpus {self.name!r} record {rid!r}: cannot read image {full} ({e})"
                raise ValueError(msg) from e
        return images


def build_vqa_sample(rec: Mapping[str, Any], cfg: Any, rng: np.random.Generator | None, train: bool) -> dict:
    """A decoded VQA sample + SampleConfig -> a processor sample with no action (see the module docstring):
    the question as instruction, the answer as the forced /cot text, zero state/actions, all-False mask."""
    images = dict(rec["images"])  # as decoded: the processor resizes each once, applying "augment"
    augments = {v: draw_augment(cfg.augment, rng if train else None) for v in images}
    return {
        "images": images,
        "augment": {v: a for v, a in augments.items() if a is not None},  # each view's crop + photometric
        "views": tuple(images),  # its own images, not the robot's cameras (the processor keeps them)
        "instruction": rec["question"],
        "cot": None,
        "cot_text": rec["answer"],
        "force_cot": True,  # the answer is the target: always in the labelled span
        "state": np.zeros(cfg.padded_width, np.float32),
        "actions": np.zeros((cfg.chunk_length, cfg.padded_width), np.float32),
        "action_mask": np.zeros((cfg.chunk_length, cfg.padded_width), bool),
        "kind": KIND,
    }


# ---------------------------------------------------------------------------------------------------------
# embodied VQA from ECoT annotations


def box_question(name: str, view: str) -> str:
    """The grounding question for one object in one view (also asked of simulator scenes: `ervla sim vqa`)."""
    return f"Where is the {name} in the {view} view? Give its box [x1, y1, x2, y2] on a 0-1000 grid."


def ecot_questions(cot: Mapping[str, Any], instruction: str, views: Sequence[str], max_boxes: int = 3):
    """A frame's ECoT JSON -> [(question, answer)]: visible objects and boxes per view (grounded frames),
    the next subtask, the gripper position per view. Coordinates are the annotator's 0-1000 grid."""
    qa: list[tuple[str, str]] = []
    grid = "on a 0-1000 grid"
    vis = (cot.get("Grounding") or {}).get("visible_objects") or {}
    for view in views:
        objs = vis.get(view) or {}
        if objs:
            names = [str(o).replace("_", " ") for o in objs]
            qa.append((f"Which objects are visible in the {view} view?", ", ".join(names)))
            for obj, box in list(objs.items())[:max_boxes]:
                b = "[" + ", ".join(str(round(float(x))) for x in box) + "]"
                name = str(obj).replace("_", " ")
                qa.append((box_question(name, view), b))
    plan = cot.get("Planning") or {}
    if plan.get("subtask_name"):
        qa.append((f"The task is: {instruction}. What should the robot do next?", str(plan["subtask_name"])))
    pose = (cot.get("Acting") or {}).get("gripper_pose") or {}
    for view in views:
        p = pose.get(view)
        if p is not None and len(p) == 2 and min(p) >= 0:
            pt = f"[{round(float(p[0]))}, {round(float(p[1]))}]"
            qa.append((f"Where is the robot's gripper in the {view} view? Give the point [x, y] {grid}.", pt))
    return qa


def write_record(
    folder: Path, rid: str, images: Mapping[str, np.ndarray], views: Sequence[str],
    qa: Sequence[tuple[str, str]], jpeg_quality: int,
) -> dict[str, Any]:  # fmt: skip
    """Save one record's images as folder/images/<rid>_<view>.jpg and return its LLaVA-layout record
    (one human / gpt turn pair per question)."""
    paths = []
    for v in views:
        rel = f"images/{rid}_{v}.jpg"
        Image.fromarray(images[v]).save(folder / rel, quality=jpeg_quality)
        paths.append(rel)
    conv = []
    for q, a in qa:
        conv += [{"from": "human", "value": q}, {"from": "gpt", "value": a}]
    return {"id": rid, "image": paths, "views": list(views), "conversations": conv}


def build_ecot_vqa(
    corpora: Sequence[str | Path],
    out: str | Path,
    *,
    name: str = "ecot-vqa",
    every: int = 5,
    views: Sequence[str] | None = None,
    max_boxes: int = 3,
    jpeg_quality: int = 90,
) -> dict[str, Any]:
    """Annotated shard folders -> a VQA corpus folder at `out` (written whole, atomically): every `every`-th
    annotated frame becomes one record with its views' images and the `ecot_questions` turns.
    views: the cameras to include (None = each corpus's). Returns counts {"records", "samples", ...}."""
    if every < 1:
        raise ValueError(f"every={every}; use >= 1 (1 = every annotated frame)")
    out = Path(out)
    records: list[dict[str, Any]] = []
    counts = {"frames_seen": 0, "annotated": 0, "records": 0, "samples": 0}
    with atomic_directory(out, overwrite=True) as tmp:
        (tmp / "images").mkdir()
        for ci, url in enumerate(corpora):
            c = Corpus(url)
            vs = list(views) if views is not None else c.views
            for row in range(0, len(c), every):
                counts["frames_seen"] += 1
                fr = c.frame(row, vs)
                if not fr["cot"]:
                    continue
                counts["annotated"] += 1
                qa = ecot_questions(fr["cot"], fr["instruction"], vs, max_boxes)
                if not qa:
                    continue
                rid = f"{ci}-{c.name}-{row:07d}"
                records.append(write_record(tmp, rid, fr["images"], vs, qa, jpeg_quality))
                counts["records"] += 1
                counts["samples"] += len(qa)
        if not records:
            raise ValueError(
                f"no annotated frames with groundable questions in {list(map(str, corpora))} "
                f"(every={every}); "
                "annotate the datasets first (ervla annotate) and build the shards with their annotations"
            )
        (tmp / VQA_FILE).write_text(json.dumps(records))
        meta = {"name": name, "source": [str(u) for u in corpora], "every": every, **counts}
        (tmp / VQA_META_FILE).write_text(json.dumps(meta, indent=2))
    logger.info(
        "embodied VQA %s: %d records, %d samples -> %s", name, counts["records"], counts["samples"], out
    )
    return counts
