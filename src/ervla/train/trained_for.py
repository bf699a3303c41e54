"""trained_for.json: the setting a checkpoint was trained for, so that `ervla eval` can default to it.

    {"format": "ervla.trained_for/1",
     "tasks": ["clearing/basic/red_can"],   simulator tasks of the training data (null: not simulator data)
     "layout_spread": 0.0,                  object placement of that data (null: unknown or mixed)
     "perturbations": [{...}],              the perturbation settings the data was generated under
     "head": "choice",                      the action head the recipe deploys (TrainConfig.deploy.head)
     "corpora": ["learn"],                  the corpora it was read from
     "observation": {"learn": {...}}}       per embodiment: views, image size, control rate, state rotation

It is derived from the corpora's corpus.json "sim" block (what `ervla sim generate` recorded per episode:
task, layout spread, perturbations; `ervla.data.corpus.write_corpus` sums them up) and from the resolved
TrainConfig, and written into each checkpoint folder before its manifest. The observation facts (image
size, control rate, views) also fill policy.json's observation spec, which `ervla serve` advertises.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

TRAINED_FOR_FILE = "trained_for.json"
TRAINED_FOR_FORMAT = "ervla.trained_for/1"


def _corpus_meta(path: str) -> dict[str, Any] | None:
    """corpus.json of a local corpus folder (None for a remote one, a VQA corpus or an unreadable one)."""
    from ervla.data.corpus import META_FILE

    try:
        return json.loads((Path(path) / META_FILE).read_text())
    except (OSError, ValueError):
        return None


def trained_for(train_config_json: str) -> dict[str, Any]:
    """The trained_for.json content of a resolved TrainConfig JSON (reads its corpora's corpus.json)."""
    cfg = json.loads(train_config_json)
    entries = cfg.get("data", {}).get("corpora") or []
    tasks: list[str] = []
    spreads: set[float] = set()
    perturbations: list[dict] = []
    sim = True
    for entry in entries:
        meta = _corpus_meta(entry.get("path", ""))
        if meta is not None and "action_dim" not in meta:  # an action-free VQA corpus: no rollouts
            continue
        block = (meta or {}).get("sim")
        if block is None:
            sim = False
            continue
        tasks += [t for t in block.get("tasks", []) if t not in tasks]
        spreads.update(float(s) for s in block.get("layout_spread", []))
        perturbations += [p for p in block.get("perturbations", []) if p not in perturbations]
    deploy = cfg.get("deploy") or {}
    choice = bool(cfg.get("model", {}).get("choice", False))
    head = "choice" if deploy.get("head") == "choice" and choice else "flow"
    return {
        "format": TRAINED_FOR_FORMAT,
        "tasks": tasks if sim and tasks else None,
        "layout_spread": spreads.pop() if sim and len(spreads) == 1 else None,
        "perturbations": perturbations if sim else None,
        "head": head,
        "corpora": [e.get("name") for e in entries],
        "observation": {
            n: {k: list(v) if isinstance(v, tuple) else v for k, v in f.items()}
            for n, f in observation_facts(train_config_json).items()
        },
    }


def observation_facts(train_config_json: str) -> dict[str, dict[str, Any]]:
    """Per embodiment (CorpusEntry.embodiment or name), what its first corpus recorded of its frames:
    {views, image_size, control_hz, state_rotation} (None where not recorded), for the checkpoint's
    observation spec and the server's metadata."""
    cfg = json.loads(train_config_json)
    data = cfg.get("data", {})
    views = (data.get("sample") or {}).get("views") or (cfg.get("model", {}).get("processor") or {}).get(
        "views"
    )
    out: dict[str, dict[str, Any]] = {}
    for entry in data.get("corpora") or []:
        name = entry.get("embodiment") or entry.get("name")
        meta = _corpus_meta(entry.get("path", ""))
        if name in out or meta is None or "action_dim" not in meta:  # the group's first; VQA has none
            continue
        used = list(views or meta.get("views") or []) or None
        size = (meta.get("image_size") or {}).get(used[0]) if used else None
        out[name] = {
            "views": None if used is None else tuple(used),
            "image_size": None if size is None else tuple(size),
            "control_hz": meta.get("fps"),
            "state_rotation": meta.get("state_rotation"),
        }
    return out


def read_trained_for(folder: str | Path) -> dict[str, Any] | None:
    """A policy folder's trained_for.json, or None when it has none (saved before it existed, or by
    ErvlaPolicy.save from a live policy)."""
    path = Path(folder) / TRAINED_FOR_FILE
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path} is not JSON ({e}); re-save the checkpoint") from None
    if not isinstance(d, dict) or d.get("format") != TRAINED_FOR_FORMAT:
        raise ValueError(f"{path}: format {d.get('format') if isinstance(d, dict) else d!r} is not "
                         f"{TRAINED_FOR_FORMAT!r}")  # fmt: skip
    return d
