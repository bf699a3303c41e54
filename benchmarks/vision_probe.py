"""Where does the tiny VLM's perception fail? Linear probes of its vision tokens and hidden states.

    taskset -c 0 .venv/bin/python benchmarks/vision_probe.py --vlm runs/vlm-s0 --out runs/probe-s0
    taskset -c 0 .venv/bin/python benchmarks/vision_probe.py --vlm runs/vlm-256 --out runs/probe-256

For a `vlm pretrain` folder (its trained `backbone/` and its random-init `base/`, the same architecture),
take held-out knowledge scenes, label every LM image token (a 2 x 2 patch window) with the object owning
most of its pixels, and fit closed-form ridge probes (`ervla.vlm.probe`) on held-out scenes. The scenes:
  - `--source corpus` (default): the pre-training's own held-out split <vlm>/corpora/scenes (every question
    a scene supports is kept there, so every object's location and its segmentation box per view can be
    read back; the owner of a pixel is the smallest box over it; no rendering);
  - `--source render`: --scenes new scenes of the `scenes` split from index --first-index on, rendered with
    the data config of <vlm>/corpora/train/vqa_meta.json, the owner map read from the segmentation.
Targets:
  - cell targets per view: is an object there (occupied), its colour and its identity (occupied cells only),
    from the raw pixels, the vision tower's output, and the LM's hidden states at the image tokens (lm0 = the
    merger's output = the LM's input, ... lmN = the last, normed, layer);
  - the object count from a view's image tokens concatenated;
  - the LM's last hidden state where the answer starts, for the knowledge questions "What colour is / What
    is the object at [box] in the front view?", "How many objects are on the table?" and the box question
    (its centre regressed, error on the 0-1000 grid), beside the model's own exact-match answer.
Each probe is fitted on 2/3 of the scenes (penalty chosen on a quarter of those) and scored on the rest,
over --splits random scene splits (mean and standard deviation); the majority class (or the training mean)
is the baseline. Rendered scenes are cached in --out (scenes.npz); results go to <out>/probe_report.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np

log = logging.getLogger("vision_probe")

CELL_TARGETS = ("occupied", "colour", "identity")
ANSWER_TYPES = ("colour", "identity", "count", "box")


def scene_config(vlm_dir: Path):
    """The SceneConfig and data seed the pre-training rendered its corpora with, and its image cap."""
    from ervla.vlm.token_labels import scene_config_from

    meta_file = vlm_dir / "corpora" / "train" / "vqa_meta.json"
    if not meta_file.is_file():
        raise SystemExit(f"{meta_file} is missing; --vlm must be a `ervla vlm pretrain` folder with corpora/")
    data = json.loads(meta_file.read_text())["data"]
    cfg = scene_config_from(data)
    report = vlm_dir / "pretrain_report.json"
    max_pixels = cfg.image_size[0] * cfg.image_size[1]
    if report.is_file():
        max_pixels = int(json.loads(report.read_text())["config"]["max_pixels"])
    return cfg, int(data["seed"]), max_pixels


def _save_scenes(path: Path, scenes: list, key: dict) -> None:
    import io

    from ervla.io_utils import atomic_write_bytes

    views = list(scenes[0].scene.images)
    objs = [
        {
            "index": s.scene.index,
            "gripper_closed": s.scene.gripper_closed,
            "objects": [
                {"name": o.name, "kind": o.kind.key, "xy": o.xy, "location": o.location, "boxes": o.boxes}
                for o in s.scene.objects
            ],
        }
        for s in scenes
    ]
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        images=np.stack([[s.scene.images[v] for v in views] for s in scenes]),
        owners=np.stack([[s.owners[v] for v in views] for s in scenes]),
        meta=np.array(json.dumps({"key": key, "views": views, "scenes": objs})),
    )
    atomic_write_bytes(path, buf.getvalue())


def _load_scenes(path: Path, key: dict) -> list | None:
    from ervla.envs.tabletop.catalog import CATALOG
    from ervla.vlm.scenes import Scene, SceneObject
    from ervla.vlm.segmentation import LabelledScene

    if not path.is_file():
        return None
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        if meta["key"] != json.loads(json.dumps(key)):
            log.info("%s holds other scenes (%s); rendering afresh", path, meta["key"])
            return None
        images, owners = z["images"], z["owners"]
    out = []
    for i, s in enumerate(meta["scenes"]):
        objects = [
            SceneObject(o["name"], CATALOG[o["kind"]], tuple(o["xy"]), o["location"], o["boxes"])
            for o in s["objects"]
        ]
        ims = {v: images[i, j] for j, v in enumerate(meta["views"])}
        scene = Scene(s["index"], key["split"], ims, objects, s["gripper_closed"])
        out.append(LabelledScene(scene, {v: owners[i, j] for j, v in enumerate(meta["views"])}))
    return out


def scenes_for(out: Path, cfg, seed: int, first: int, n: int) -> list:
    from ervla.vlm.segmentation import render_labelled

    key = {"split": "scenes", "seed": seed, "first": first, "n": n, "scene": repr(cfg)}
    cache = out / "scenes.npz"
    scenes = _load_scenes(cache, key)
    if scenes is not None:
        log.info("read %d scenes from %s", len(scenes), cache)
        return scenes
    t0 = time.perf_counter()
    scenes = []
    for i in range(n):
        scenes.append(render_labelled("scenes", first + i, seed, cfg))
        if (i + 1) % 100 == 0:
            log.info("rendered %d/%d scenes (%.2f s each)", i + 1, n, (time.perf_counter() - t0) / (i + 1))
    _save_scenes(cache, scenes, key)
    log.info("rendered %d scenes in %.1f min -> %s", n, (time.perf_counter() - t0) / 60, cache)
    return scenes


def cell_rows(scenes: list, grid: tuple[int, int], min_pixels: int, view: str):
    """Per (scene, cell) of `view`: scene id, owner object (-1 none), its colour and identity."""
    from ervla.vlm.segmentation import cell_owners

    group, owner, colour, ident = [], [], [], []
    for i, s in enumerate(scenes):
        own = cell_owners(s.owners[view], grid, min_pixels)
        group += [i] * len(own)
        owner += own.tolist()
        colour += [s.scene.objects[k].kind.color if k >= 0 else "" for k in own]
        ident += [s.scene.objects[k].name if k >= 0 else "" for k in own]
    return np.array(group), np.array(owner), np.array(colour), np.array(ident)


def run_probes(scenes, questions, feats: dict, pixels: np.ndarray, views, args) -> list[dict]:
    """Every probe over every scene split -> rows {target, view, source, model: [scores], baseline...}."""
    from ervla.vlm.probe import ProbeConfig, probe_classes, probe_values, split_groups

    cfg = ProbeConfig(seed=args.seed)
    grid = next(iter(feats.values())).grid
    rows: dict[tuple, dict] = {}

    def add(target, view, source, model, res):
        r = rows.setdefault(
            (target, view, source),
            {
                "target": target,
                "view": view,
                "source": source,
                "kind": res.kind,
                "scores": {},
                "baseline": [],
            },
        )
        r["scores"].setdefault(model, []).append(res.score)
        if model == "pixels" or model == "trained":
            r["baseline"].append(res.baseline)
        r["n_test"] = res.n_test
        r.setdefault("lam", {}).setdefault(model, []).append(res.lam)

    q_types = np.array([q.type for q in questions])
    q_scene = np.array([q.scene for q in questions])
    for split in range(args.splits):
        scene_ids = np.arange(len(scenes))
        train_scene = split_groups(scene_ids, 1 / 3, args.seed + 1000 * split + 1)
        for vi, view in enumerate(views):
            group, owner, colour, ident = cell_rows(scenes, grid, args.min_pixels, view)
            tr = train_scene[group]
            occ = owner >= 0
            sources = {"pixels": {"pixels": pixels[:, vi].reshape(len(group), -1)}}
            for model, f in feats.items():
                for src, x in f.cells.items():
                    sources.setdefault(src, {})[model] = x[:, vi].reshape(len(group), -1)
            for src, by_model in sources.items():
                if args.sources and src not in args.sources:
                    continue
                for model, X in by_model.items():
                    add("occupied", view, src, model, probe_classes(X, occ, group, tr, cfg))
                    for name, lab in (("colour", colour), ("identity", ident)):
                        res = probe_classes(X[occ], lab[occ], group[occ], tr[occ], cfg)
                        add(name, view, src, model, res)
                    # count of objects on the table from the view's tokens concatenated
                    Xs = X.reshape(len(scenes), -1)
                    n_on = np.array([sum(o.location == "table" for o in s.scene.objects) for s in scenes])
                    add("count", view, src, model, probe_classes(Xs, n_on, scene_ids, train_scene, cfg))
        for t in ANSWER_TYPES:
            sel = q_types == t
            if not sel.any():  # --count-only asks no colour / identity / box question
                continue
            g, tr = q_scene[sel], train_scene[q_scene[sel]]
            tgt = [q.target for q, s in zip(questions, sel, strict=True) if s]
            for model, f in feats.items():
                X = f.answer[sel]
                res = (
                    probe_values(X, np.array(tgt, float), g, tr, cfg)
                    if t == "box"
                    else probe_classes(X, np.array(tgt), g, tr, cfg)
                )
                add(t, "front q", "answer", model, res)
                if t != "box":
                    own = rows.setdefault(
                        (t, "front q", "own answer"),
                        {
                            "target": t,
                            "view": "front q",
                            "source": "own answer",
                            "kind": "class",
                            "scores": {},
                            "baseline": [],
                        },
                    )
                    own["scores"].setdefault(model, []).append(float(f.correct[sel][~tr].mean()))
                    own["n_test"] = int((~tr).sum())
    return list(rows.values())


def format_table(rows: list[dict]) -> str:
    """Rows sorted by target and view: trained / base / baseline, mean (sd) over the scene splits."""

    def cell(v, digits: int) -> str:
        return f"{np.mean(v):.{digits}f} ({np.std(v):.{digits}f})".rjust(15) if v else " " * 15

    cols = ("target", "view", "source", "trained", "base", "majority/mean", "n test")
    lines = [
        f"{cols[0]:<9} {cols[1]:<8} {cols[2]:<11} " + " ".join(f"{c:>15}" for c in cols[3:6]) + "  n test"
    ]
    for r in rows:
        sc, d = r["scores"], 1 if r["kind"] == "value" else 3
        trained = sc.get("trained") or sc.get("pixels")
        lines.append(
            f"{r['target']:<9} {r['view']:<8} {r['source']:<11} {cell(trained, d)} {cell(sc.get('base'), d)} "
            f"{cell(r['baseline'], d)} {r['n_test']:>7}"
        )
    lines.append("classes: held-out accuracy; box: mean centre error on the 0-1000 grid (lower is better;")
    lines.append("baseline: the training mean centre); mean (sd) over scene splits; pixels: no model")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import torch

    from _common import pin_one_core

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--vlm", type=Path, default=Path("/work/runs/vlm-s0"), help="a `ervla vlm pretrain` folder"
    )
    ap.add_argument("--out", type=Path, default=None, help="results folder (default: <vlm>/probe)")
    ap.add_argument(
        "--source",
        choices=("corpus", "render"),
        default="corpus",
        help="corpus: the held-out scenes of <vlm>/corpora/scenes, labelled from their questions (the "
        "simulator's segmentation boxes; no rendering); render: --scenes new scenes, segmentation owner maps",
    )
    ap.add_argument("--scenes", type=int, default=600, help="scenes rendered and probed (--source render)")
    ap.add_argument("--first-index", type=int, default=10_000, help="index of the first scene of the split")
    ap.add_argument("--splits", type=int, default=3, help="random 2/3 : 1/3 scene splits averaged")
    ap.add_argument("--min-pixels", type=int, default=6, help="pixels an object needs to own an image token")
    ap.add_argument("--seed", type=int, default=0, help="scene splits, penalty choice and question picks")
    ap.add_argument(
        "--sources",
        type=lambda v: tuple(x for x in v.split(",") if x),
        default=(),
        help="image-token sources to probe, comma-separated (pixels, tower, lm0, ..., lmN; default: all)",
    )
    ap.add_argument(
        "--count-only",
        action="store_true",
        help="ask each scene only its count question (one forward per scene and model: the image-token "
        "probes and the count answer, not the colour / identity / box answers); ~4x fewer forwards",
    )
    ap.add_argument("--batch", type=int, default=32, help="questions per forward")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    pinned = pin_one_core()
    torch.set_num_threads(1)
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one rasteriser thread: the run owns one core
    from ervla.vlm.pretrain import Vlm
    from ervla.vlm.probe import cell_pixels, probe_questions, vlm_features

    out = args.out or args.vlm / "probe"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cfg, seed, max_pixels = scene_config(args.vlm)
    if args.source == "render":
        labelled = scenes_for(out, cfg, seed, args.first_index, args.scenes)
        scene_info = {"split": "scenes", "seed": seed, "first_index": args.first_index, "n": args.scenes}
    else:
        from ervla.data.vqa import VqaCorpus
        from ervla.vlm.probe import labelled_from_record

        corpus = VqaCorpus(args.vlm / "corpora" / "scenes")
        labelled = [labelled_from_record(corpus.record(r)) for r in range(corpus.num_records)]
        scene_info = {"corpus": str(args.vlm / "corpora" / "scenes"), "n": len(labelled), "labels": "boxes"}
    scenes = [s.scene for s in labelled]
    t_render = time.perf_counter() - t0
    questions = probe_questions(scenes, "front", args.seed)
    if args.count_only:
        questions = [q for q in questions if q.type == "count"]
    feats, times = {}, {}
    for model, folder in (("trained", args.vlm / "backbone"), ("base", args.vlm / "base")):
        t1 = time.perf_counter()
        vlm = Vlm.load(folder)
        feats[model] = vlm_features(vlm, scenes, questions, max_pixels, args.batch)
        times[model] = round(time.perf_counter() - t1, 1)
        log.info("%s features of %d questions in %.1f s", model, len(questions), times[model])
    grid = feats["trained"].grid
    views = list(cfg.views)
    pixels = np.stack([[cell_pixels(s.images[v], grid) for v in views] for s in scenes])
    t2 = time.perf_counter()
    rows = run_probes(labelled, questions, feats, pixels, views, args)
    t_probe = time.perf_counter() - t2
    table = format_table(rows)
    print(table)
    report = {
        "command": " ".join(sys.argv),
        "vlm": str(args.vlm),
        "scenes": scene_info,
        "image_size": list(cfg.image_size),
        "token_grid": list(grid),
        "splits": args.splits,
        "probe": "closed-form ridge on standardised features, one-vs-rest argmax for classes; penalty "
        "(x training rows) from 1e-3..1e4 chosen on 25% of the training scenes; 2/3 : 1/3 scene splits",
        "min_pixels": args.min_pixels,
        "seconds": {"render": round(t_render, 1), "features": times, "probes": round(t_probe, 1)},
        "pinned": pinned,
        "rows": rows,
        "table": table,
    }
    from ervla.io_utils import atomic_write_json

    atomic_write_json(out / "probe_report.json", report)
    log.info("wrote %s (%.1f min in all)", out / "probe_report.json", (time.perf_counter() - t0) / 60)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
