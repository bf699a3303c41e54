"""Prompt building for ERVLA: images, instruction, /cot or /no_cot, CoT span, control-query turn.

Sequence layout, shown in the Qwen-VL chat format (one line per camera view, views in a fixed order); the
chat tokens, image placeholders and per-token inputs of other families come from their backbone adapter
(`ervla.model.vlm.adapters`, chosen from the checkpoint's config `model_type`), the layout is the same:

    <|im_start|>user\\n
    {view}: <|vision_start|><|image_pad|> x n<|vision_end|>\\n  (every view)
    {instruction} /cot<|im_end|>\\n                        (or /no_cot)
    <|im_start|>assistant\\n
    <cot>{CoT text}</cot><|im_end|>\\n                     <- the semantic prefix ends here (m_cond)
    <state><a_0>..<a_{T-1}><score>                        the control-query turn (T + 2 tokens)

With /no_cot the CoT span is the empty block `<cot></cot>` (as in the paper's appendix C), so both modes
share one layout and the control-query turn always follows the same tokens. Labels: the CoT text tokens and
the closing `</cot>` (which teaches generation to stop); -100 everywhere else, and everywhere for /no_cot.
Batches are RIGHT padded, so every sample's semantic prefix starts at position 0 and occupies
`[0, prefix_len)`; `generation_prompt` is LEFT padded because HF `generate` appends on the right.

Every structural piece is an added special token, so the CoT text is tokenized on its own, exactly as it
would be generated; segments are tokenized separately and concatenated (no offset bookkeeping).

CoT serialization (`serialize_cot`): one `label: value` line per selected field, in `cot_fields` order.
Text fields verbatim; `plan: 1. a; 2. b`; spatial fields per view `gripper: cam0 [508, 234]; cam1 [..]`,
`trajectory: cam0 [[504, 234], [500, 234]]` (the annotator's [-1, -1] padding points dropped),
`objects: cam0 {moka_pot_1: [395, 527, 688, 789], ...}`; coordinates as integers (the annotator's [0, 1000]
grid). A field absent or empty in a frame's JSON is left out (the annotator prunes unreliable fields).
"""

from __future__ import annotations

import json
import logging
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ervla.data.images import resize_image
from ervla.model.vlm.adapters import BackboneAdapter, adapter_for, load_config, resolve_model_id
from ervla.model.vlm.adapters.qwen import IM_END, IM_START, IMAGE_PAD, VISION_END, VISION_START  # noqa: F401
from ervla.model.vlm.backbone import (
    COT_CLOSE,
    COT_OPEN,
    COT_TOGGLE,
    EXTRAS_CONFIG,
    NO_COT_TOGGLE,
    SCORE_TOKEN,
    STATE_TOKEN,
    action_query_token,
    add_special_tokens,
    special_token_ids,
)

logger = logging.getLogger(__name__)

# ProcessorConfig beside the tokenizer files; T (action_horizon) only where no backbone file
# (`ervla.model.vlm.backbone.EXTRAS_CONFIG`, which holds the model's T) shares the folder: one copy on disk
PROCESSOR_CONFIG = "ervla_processor.json"

# ---------------------------------------------------------------------------------------------------------
# CoT serialization


def _num(x: Any) -> str:
    if isinstance(x, bool) or not isinstance(x, int | float | np.integer | np.floating):
        raise TypeError(f"expected a number, got {x!r}")
    return str(round(float(x)))


def _value(v: Any) -> str:
    """Nested lists / dicts of numbers -> `[1, 2]`, `[[1, 2], [3, 4]]`, `{name: [1, 2, 3, 4]}`."""
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k}: {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return _num(v)


def _text(v: Any) -> str:
    return str(v).strip()


def _plan(v: Any) -> str:
    steps = []
    for i, step in enumerate(v, start=1):
        text = step.get("subtask", "") if isinstance(step, Mapping) else step
        num = step.get("id", i) if isinstance(step, Mapping) else i
        if str(text).strip():
            steps.append(f"{num}. {str(text).strip()}")
    return "; ".join(steps)


def _is_pad_point(p: Any) -> bool:
    return isinstance(p, list | tuple | np.ndarray) and len(p) == 2 and all(float(c) == -1 for c in p)


def _per_view(v: Any, drop_pad_points: bool = False) -> str:
    """view -> value mapping -> `cam0 X; cam1 Y`; a bare value (no views) is written as is."""
    if not isinstance(v, Mapping):
        v = {None: v}
    parts = []
    for view, x in v.items():
        if drop_pad_points and isinstance(x, list | tuple | np.ndarray):
            x = [p for p in x if not _is_pad_point(p)]
        if x is None or (hasattr(x, "__len__") and len(x) == 0):
            continue
        parts.append(_value(x) if view is None else f"{view} {_value(x)}")
    return "; ".join(parts)


# field -> (label in the text, JSON paths tried in order (the paper's two spellings), formatter)
_FIELDS: dict[str, tuple[str, tuple[tuple[str, str], ...], Callable[[Any], str]]] = {
    "goal": ("goal", (("Understanding", "goal"),), _text),
    "plan": ("plan", (("Planning", "plan"),), _plan),
    "subtask": ("subtask", (("Planning", "subtask_name"), ("Planning", "subtask")), _text),
    "reasoning": ("reasoning", (("Planning", "subtask_reasoning"), ("Planning", "reasoning")), _text),
    "movement": ("movement", (("Acting", "movement_description"), ("Acting", "movement")), _text),
    "gripper": ("gripper", (("Acting", "gripper_pose"), ("Acting", "gripper")), _per_view),
    "trajectory": (
        "trajectory",
        (("Acting", "waypoint_px"), ("Acting", "point_trajectory")),
        lambda v: _per_view(v, drop_pad_points=True),
    ),
    "bbox": ("objects", (("Grounding", "visible_objects"), ("Grounding", "bboxes")), _per_view),
}
COT_FIELDS: tuple[str, ...] = tuple(_FIELDS)  # every field name `cot_fields` may contain


def serialize_cot(cot: Mapping[str, Any] | str | None, fields: Sequence[str]) -> str:
    """Frame JSON (Understanding / Grounding / Planning / Acting) -> CoT text of `fields`; see module doc."""
    if cot is None:
        return ""
    if isinstance(cot, str):
        cot = json.loads(cot)
    if not isinstance(cot, Mapping):
        raise TypeError(f"cot must be the frame JSON (a mapping) or None, got {type(cot).__name__}")
    lines = []
    for name in fields:
        if name not in _FIELDS:
            raise ValueError(f"unknown CoT field {name!r}; choose from {COT_FIELDS}")
        label, paths, fmt = _FIELDS[name]
        for group, key in paths:
            value = (cot.get(group) or {}).get(key)
            if value is not None:
                break
        text = fmt(value) if value is not None else ""
        if text:
            lines.append(f"{label}: {text}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------
# the processor


def saved_horizon(folder: Path, given: int | None = None) -> int:
    """The action horizon T of a processor folder, from its one place: the model's. That is `given` (the
    caller's BackboneConfig.action_horizon) or the backbone file saved in the same folder
    (`ervla.model.vlm.backbone.EXTRAS_CONFIG`, a checkpoint's backbone/); a processor file written before T
    lived there only (or a processor folder of its own) holds a copy. Every value found must agree: a
    mismatch names both places, and a folder with none is an error, never a default."""
    files: list[tuple[Path, int]] = []  # (file, T) of the copies on disk, the backbone's first
    for name in (EXTRAS_CONFIG, PROCESSOR_CONFIG):
        path = folder / name
        value = json.loads(path.read_text()).get("action_horizon") if path.is_file() else None
        if value is not None:
            files.append((path, int(value)))
    if not files:
        if given is None:
            raise ValueError(
                f"{folder} records no action horizon (no {EXTRAS_CONFIG}, no action_horizon in "
                f"{PROCESSOR_CONFIG}); pass action_horizon=T, the model's BackboneConfig.action_horizon"
            )
        return int(given)
    (where, value), fix = files[0], "the processor and the model must come from one checkpoint"
    for other, v in files[1:]:
        if v != value:
            raise ValueError(
                f"{other} says action_horizon={v}, but {where} says action_horizon={value}; {fix}"
            )
    if given is not None and int(given) != value:
        raise ValueError(
            f"{where} says action_horizon={value}, but the model's is {given} "
            f"(BackboneConfig.action_horizon); {fix}"
        )
    return value


@dataclass(frozen=True)
class ProcessorConfig:
    cot_fields: tuple[str, ...] = COT_FIELDS  # serialized CoT fields, in this order (the field ablation)
    p_cot: float = 0.5  # probability of /cot during training (reasoning dropout); 0 = never, 1 = always
    max_image_pixels: int = 90_000  # resize cap per image (paper: 90,000)
    max_length: int | None = None  # longest allowed sample in tokens; longer raises (never truncated)
    views: tuple[str, ...] | None = None  # camera views in prompt order; None = each sample's sorted keys

    def __post_init__(self) -> None:
        bad = [f for f in self.cot_fields if f not in _FIELDS]
        if bad:
            raise ValueError(f"ProcessorConfig.cot_fields has unknown fields {bad}; choose from {COT_FIELDS}")
        if len(set(self.cot_fields)) != len(self.cot_fields):
            raise ValueError(f"ProcessorConfig.cot_fields={self.cot_fields} repeats a field; list each once")
        if not 0.0 <= self.p_cot <= 1.0:
            raise ValueError(f"ProcessorConfig.p_cot={self.p_cot}; it is a probability in [0, 1]")
        if self.max_image_pixels <= 0:
            raise ValueError(f"ProcessorConfig.max_image_pixels={self.max_image_pixels}; it must be > 0")
        if self.max_length is not None and self.max_length <= 0:
            raise ValueError(f"ProcessorConfig.max_length={self.max_length}; use None or a positive length")
        if self.views is not None and (len(set(self.views)) != len(self.views) or not all(self.views)):
            raise ValueError(f"ProcessorConfig.views={self.views} must be unique, non-empty view names")


@dataclass
class _Encoded:
    ids: list[int]  # token ids of one sample
    labels: list[int]  # same length; -100 outside the CoT span
    prefix_len: int  # m_cond
    use_cot: bool  # /cot (True) or /no_cot
    user_len: int  # end of the user turn (PaliGemma's bidirectional prefix)


class ErvlaProcessor:
    """Samples -> model batch; see the module docstring for the layout.

    sample: {"images": {view: (H, W, 3) uint8}, "instruction": str, "cot": frame JSON | None,
             "force_cot": bool | None, optional "cot_text": str (an already serialized / generated CoT,
             used verbatim instead of "cot", e.g. for `cot` and `refresh=k` inference)}.
    /cot vs /no_cot: force_cot decides if given; otherwise in training /cot with probability p_cot (one
    rng draw per sample, always, so the stream position does not depend on the data) when the sample has
    CoT text; outside training /cot only if "cot_text" is given (inference default: /no_cot). A sample
    without CoT text (cot None, or none of the selected fields present) is /no_cot. rng None in training
    means an unseeded `random.Random()`: pass a seeded one for reproducible (resumable) runs.
    """

    def __init__(
        self,
        tokenizer: Any,
        image_processor: Any,
        cfg: ProcessorConfig,
        action_horizon: int,
        adapter: BackboneAdapter | None = None,
    ):
        from ervla.model.vlm.adapters.qwen import QwenVLAdapter

        self.tokenizer = tokenizer  # must already hold ERVLA's special tokens (backbone.add_special_tokens)
        self.image_processor = image_processor  # the family's (PIL) image processor
        self.cfg = cfg  # prompt / CoT / dropout settings
        self.action_horizon = action_horizon  # T, number of <a_i> tokens (BackboneConfig.action_horizon)
        self.token_ids = special_token_ids(tokenizer, action_horizon)  # ERVLA token -> id
        # chat format, image placeholders, per-token inputs of the backbone family (None: Qwen-VL)
        self.adapter = adapter if adapter is not None else QwenVLAdapter(None)
        self.adapter.bind(tokenizer, image_processor)
        self.image_token_id = self.adapter.image_token_id  # must equal the model's
        if tokenizer.pad_token_id is None:
            raise ValueError(
                "the tokenizer has no pad token; set tokenizer.pad_token (Qwen: '<|endoftext|>')"
            )
        # ids no free text may contain: they would be mistaken for prompt structure or control tokens
        self._reserved = set(tokenizer.added_tokens_decoder)
        ctrl = [STATE_TOKEN, *(action_query_token(i) for i in range(action_horizon)), SCORE_TOKEN]
        self._control = [self.token_ids[t] for t in ctrl]  # the control-query turn

    @classmethod
    def from_pretrained(
        cls, model_id: str | Path, cfg: ProcessorConfig | None = None, action_horizon: int | None = None
    ) -> ErvlaProcessor:
        """Tokenizer + image processor of a hub id / folder; cfg defaults to the folder's saved one, T to
        the model's (`saved_horizon`: the caller's, or the backbone file in the folder; never a guess).
        The family adapter comes from the folder's HF config (a Qwen-VL adapter when it has none)."""
        from transformers import AutoImageProcessor, AutoTokenizer

        model_id = resolve_model_id(str(model_id))
        saved = Path(model_id) / PROCESSOR_CONFIG
        meta = json.loads(saved.read_text()) if saved.is_file() else {}
        if cfg is None:
            fields = meta.get("config", {})
            cfg = ProcessorConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
        folder = Path(model_id)
        config = load_config(model_id) if (folder / "config.json").is_file() or not folder.exists() else None
        adapter = adapter_for(config) if config is not None else None  # refuses a family by name first
        action_horizon = saved_horizon(folder, action_horizon)
        tokenizer = AutoTokenizer.from_pretrained(model_id)
        add_special_tokens(tokenizer, action_horizon)
        return cls(tokenizer, AutoImageProcessor.from_pretrained(model_id), cfg, action_horizon, adapter)

    @classmethod
    def for_backbone(cls, backbone: Any, cfg: ProcessorConfig | None = None) -> ErvlaProcessor:
        """Share the backbone's tokenizer; image processor from its model_id; checks the image token id."""
        from transformers import AutoImageProcessor

        model_id = resolve_model_id(backbone.cfg.model_id)
        image_processor = AutoImageProcessor.from_pretrained(model_id)
        config = backbone.vlm.config
        proc = cls(
            backbone.tokenizer,
            image_processor,
            cfg or ProcessorConfig(),
            backbone.cfg.action_horizon,
            adapter_for(config),
        )
        model_image_id = getattr(config, "image_token_id", None)
        if model_image_id is None:
            model_image_id = getattr(config, "image_token_index", proc.image_token_id)
        if model_image_id != proc.image_token_id:
            name = proc.tokenizer.convert_ids_to_tokens(proc.image_token_id)
            raise ValueError(
                f"tokenizer {name} id {proc.image_token_id} != model image_token_id {model_image_id}; "
                f"load tokenizer and model from the same checkpoint ({backbone.cfg.model_id})"
            )
        return proc

    def save_pretrained(self, path: str | Path) -> None:
        """Tokenizer + image processor + our config, loadable with `from_pretrained(path)`."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.tokenizer.save_pretrained(path)
        self.image_processor.save_pretrained(path)
        config = self.adapter.config
        if config is not None and not (path / "config.json").is_file():
            config.save_pretrained(path)  # the family (model_type) and the ids its adapter reads
        meta: dict[str, Any] = {"format": 1, "config": asdict(self.cfg)}
        if not (
            path / EXTRAS_CONFIG
        ).is_file():  # a processor folder of its own records the T it was built for
            meta["action_horizon"] = self.action_horizon
        (path / PROCESSOR_CONFIG).write_text(json.dumps(meta, indent=2))

    # ------------------------------------------------------------------------------------------------

    def serialize(self, cot: Mapping[str, Any] | str | None) -> str:
        """The CoT text of `cot` under this processor's `cot_fields`."""
        return serialize_cot(cot, self.cfg.cot_fields)

    def __call__(
        self,
        samples: list[dict],
        train: bool,
        rng: random.Random | np.random.Generator | None = None,
    ) -> dict[str, Tensor]:
        """samples -> input_ids / attention_mask / labels (B, S) + the family's per-token inputs (Qwen:
        mm_token_type_ids), its image tensors (Qwen: pixel_values (P, D), image_grid_thw (N_img, 3)),
        image_sample / image_rows (N_img,) (owner sample, pixel rows of each image), prefix_len (B,),
        cot_mask (B,) bool; right padded."""
        if train and rng is None:
            rng = random.Random()
        images, grids = self._images(samples)
        encoded = []
        for i, sample in enumerate(samples):
            draw = rng.random() if train else None  # one draw per sample, always
            cot_text = self._cot_text(sample, i)
            encoded.append(
                self._encode(sample, i, grids[i], cot_text, self._use_cot(sample, i, cot_text, draw))
            )
        return self._collate(encoded, images, left_pad=False)

    def generation_prompt(self, samples: list[dict]) -> dict[str, Tensor]:
        """Prefix for `cot` inference: up to `<cot>` after a /cot user turn; LEFT padded for generate."""
        images, grids = self._images(samples)
        encoded = [self._encode(s, i, grids[i], None, True) for i, s in enumerate(samples)]
        return self._collate(encoded, images, left_pad=True)

    def cot_ids(self, text: str) -> list[int]:
        """A CoT text's token ids, tokenized as a /cot prompt holds it (`cot_text`); a ValueError when the
        text would inject a structural token (`</cot>`, `<state>`, an image or action token, ...)."""
        return self._tok(text, None, "CoT text")

    def decode_cot(self, new_ids: Tensor | Sequence[int]) -> str:
        """Generated ids (N,) -> CoT text (up to `</cot>` / end of turn, special tokens removed)."""
        ids = [int(x) for x in new_ids]
        stops = {self.token_ids[COT_CLOSE], *self.adapter.stop_tokens()}
        cut = next((k for k, x in enumerate(ids) if x in stops), len(ids))
        return self.tokenizer.decode(ids[:cut], skip_special_tokens=True)

    # ------------------------------------------------------------------------------------------------

    def _views(self, sample: dict, i: int) -> list[str]:
        imgs = sample.get("images")
        if not isinstance(imgs, Mapping) or not imgs:
            raise ValueError(f"sample {i} has no 'images' mapping view -> (H, W, 3) uint8 frame")
        if sample.get("views") is not None:  # its own images (auxiliary VQA), not the robot's cameras
            return list(sample["views"])
        if self.cfg.views is None:
            return sorted(imgs)
        missing = [v for v in self.cfg.views if v not in imgs]
        if missing:
            raise ValueError(
                f"sample {i} has no image for views {missing} (it has {sorted(imgs)}); add them or set "
                "ProcessorConfig.views to the views every sample has"
            )
        return list(self.cfg.views)

    def _images(self, samples: list[dict]) -> tuple[dict[str, Tensor], list[list[list[int]]]]:
        """All frames of the batch (sample-major, view order) -> image tensors + per-sample, per-view
        placeholder ids."""
        frames, owners = [], []
        for i, sample in enumerate(samples):
            augments = sample.get("augment") or {}  # view -> ImageAugment (`ervla.data.images`), training
            for view in self._views(sample, i):
                img = np.asarray(sample["images"][view])
                if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                    raise ValueError(
                        f"sample {i} view {view!r}: image of shape {img.shape} dtype {img.dtype}, "
                        "expected (H, W, 3) uint8"
                    )
                # the one resize of the image, to the size the family's tower takes under the cap (training
                # and inference alike, so a policy sees the image-token count its checkpoint learned on); a
                # training sample's crop and photometric draws are applied in the same pass
                size = self.adapter.image_size(img.shape[0], img.shape[1], self.cfg.max_image_pixels)
                aug, resample = augments.get(view), self.adapter.image_resample()
                img = resize_image(img, size, resample) if aug is None else aug.apply(img, size, resample)
                frames.append(img)
                owners.append(i)
        out = self.adapter.images(frames, self.cfg.max_image_pixels)
        holders: list[list[list[int]]] = [[] for _ in samples]
        for owner, ids in zip(owners, out.placeholders, strict=True):
            holders[owner].append(ids)
        tensors = {
            **out.tensors,
            "image_sample": torch.tensor(owners, dtype=torch.long),  # (N_img,) owner sample of each image
            "image_rows": torch.tensor(out.rows, dtype=torch.long),  # (N_img,) its rows in pixel_values
        }
        return tensors, holders

    def _cot_text(self, sample: dict, i: int) -> str:
        if sample.get("cot_text") is not None:
            return str(sample["cot_text"])
        try:
            return self.serialize(sample.get("cot"))
        except (TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"sample {i}: cannot serialize its 'cot' frame JSON: {e}") from e

    def _use_cot(self, sample: dict, i: int, cot_text: str, draw: float | None) -> bool:
        force = sample.get("force_cot")
        if force is not None:
            if force and not cot_text:
                raise ValueError(
                    f"sample {i} has force_cot=True but no CoT text under cot_fields={self.cfg.cot_fields}; "
                    "give it a 'cot' frame JSON with those fields (or 'cot_text') or drop force_cot"
                )
            return bool(force)
        if draw is None:  # not training: reason only if a CoT text was handed in
            return sample.get("cot_text") is not None and bool(cot_text)
        return bool(cot_text) and draw < self.cfg.p_cot

    def _tok(self, text: str, i: int | None, what: str) -> list[int]:
        # view names and instructions repeat in every sample: the adapter's cache; CoT texts rarely do
        if what == "CoT text" or self.adapter.tokenizer is not self.tokenizer:
            ids = self.tokenizer(text, add_special_tokens=False)["input_ids"]
        else:
            ids = self.adapter.tok(text)
        bad = self._reserved.intersection(ids)
        if bad:
            names = sorted(self.tokenizer.convert_ids_to_tokens(sorted(bad)))
            where = "" if i is None else f"sample {i}: "  # None: one text, not a sample of a batch
            raise ValueError(f"{where}its {what} contains reserved tokens {names}; remove them")
        return ids

    def _encode(
        self, sample: dict, i: int, holders: list[list[int]], cot_text: str | None, use_cot: bool
    ) -> _Encoded:
        """One sample -> ids/labels. cot_text None = generation prompt (stops after `<cot>`)."""
        instruction = str(sample.get("instruction") or "").strip()
        if not instruction:
            raise ValueError(f"sample {i} has an empty 'instruction'; every sample needs the task text")
        views = [
            (self._tok(f"{view}: ", i, "view name"), ids)
            for view, ids in zip(self._views(sample, i), holders, strict=True)
        ]
        toggle = self.token_ids[COT_TOGGLE if use_cot else NO_COT_TOGGLE]
        ids = self.adapter.user_turn(views, [*self._tok(instruction + " ", i, "instruction"), toggle])
        user_len = len(ids)
        ids += [*self.adapter.assistant_open(), self.token_ids[COT_OPEN]]
        labels = [-100] * len(ids)
        if cot_text is None:
            return _Encoded(ids, labels, len(ids), True, user_len)
        cot_ids = [*self._tok(cot_text, i, "CoT text"), self.token_ids[COT_CLOSE]] if use_cot else []
        ids += cot_ids or [self.token_ids[COT_CLOSE]]
        labels += cot_ids or [-100]
        tail = self.adapter.turn_close()
        ids, labels = ids + tail, labels + [-100] * len(tail)
        prefix_len = len(ids)
        ids += self._control
        labels += [-100] * len(self._control)
        if self.cfg.max_length is not None and len(ids) > self.cfg.max_length:
            n_image = sum(len(h) for h in holders)
            raise ValueError(
                f"sample {i} is {len(ids)} tokens, over ProcessorConfig.max_length={self.cfg.max_length} "
                f"({n_image} image tokens, {len(cot_ids)} CoT tokens); raise max_length, lower "
                "max_image_pixels or select fewer cot_fields"
            )
        return _Encoded(ids, labels, prefix_len, use_cot, user_len)

    def _collate(self, enc: list[_Encoded], images: dict[str, Tensor], left_pad: bool) -> dict[str, Tensor]:
        b, s = len(enc), max(len(e.ids) for e in enc)
        input_ids = torch.full((b, s), self.tokenizer.pad_token_id, dtype=torch.long)
        labels = torch.full((b, s), -100, dtype=torch.long)
        attention_mask = torch.zeros((b, s), dtype=torch.long)
        user_end = torch.zeros(b, dtype=torch.long)
        for r, e in enumerate(enc):
            span = slice(s - len(e.ids), s) if left_pad else slice(0, len(e.ids))
            input_ids[r, span] = torch.tensor(e.ids)
            labels[r, span] = torch.tensor(e.labels)
            attention_mask[r, span] = 1
            user_end[r] = span.start + e.user_len
        batch = {
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            **self.adapter.token_inputs(input_ids, attention_mask, user_end),
            **images,
        }
        if left_pad:  # a generation prompt: no labels, no control-query turn
            return batch
        batch["labels"] = labels
        batch["prefix_len"] = torch.tensor([e.prefix_len for e in enc], dtype=torch.long)
        batch["cot_mask"] = torch.tensor([e.use_cot for e in enc], dtype=torch.bool)
        return batch
