"""`ervla corpus build DATASET --out DIR`: training shards (frames joined with their Embodied-CoT
annotations) from any dataset `ervla.data.source.open_source` reads, ready for `ervla train --corpus DIR`.

The annotations default to the ones `ervla annotate DATASET` writes (`<dataset>/annotations/ecot`); frames
without one get a null CoT (they still train the action expert, /no_cot). Annotations made from other
content than the dataset's episodes now hold (an edit after annotation, another dataset's folder) are
refused by name (`ervla.annotate.provenance`); corpus.json records the fingerprints of both sources.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ervla.locks import output_lock

logger = logging.getLogger(__name__)

DEFAULT_ANNOTATIONS = Path("annotations") / "ecot"  # where `ervla annotate` writes, inside the dataset


@dataclass(frozen=True)
class CorpusBuildArgs:
    """Write training shards from a dataset and its Embodied-CoT annotations (for `ervla train --corpus`)."""

    dataset: tyro.conf.Positional[Path]  # LeRobot folder (v3.0/v2.1), HDF5 demo file, or a Hub dataset id
    out: Path  # shard folder to write; one that exists and is not empty is refused without --overwrite
    name: str | None = None  # corpus label in logs and metrics; default: the dataset folder's name
    spec: str | None = None  # embodiment spec: built-in name or YAML/JSON path (ervla datasets need none)
    annotations: Path | None = None  # annotation folder; default <dataset>/annotations/ecot when present
    no_annotations: bool = False  # write shards without CoT even if annotations exist
    views: tuple[str, ...] = ()  # cameras to keep; () = all
    image_format: Literal["jpeg", "png"] = "jpeg"  # frame encoding in the shards (png: lossless, larger)
    # rotation format of the state's rotation blocks; rot6d is what the embedded simulator sends, euler_xyz
    # what vlabench-post's delta actions read (its data.state_rotation refuses a corpus written otherwise)
    state_rotation: Literal["rot6d", "euler_xyz", "axis_angle", "quat_xyzw"] = "rot6d"
    skip_invalid: bool = True  # skip (and count) invalid episodes instead of stopping at the first one
    push_to_hub: str | None = None  # then upload the shard folder to this Hub dataset repo (org/name)
    # replace an existing --out: the new shards are built beside it and swapped in only once complete, so
    # a failed or interrupted build leaves the old corpus as it was
    overwrite: bool = False


@dataclass(frozen=True)
class CorpusInfoArgs:
    """Summarize a shard folder: episodes, frames, views, widths, annotated frames."""

    corpus: tyro.conf.Positional[Path]  # a shard folder written by `ervla corpus build`


@dataclass(frozen=True)
class CorpusVqaArgs:
    """Embodied VQA (visible objects, boxes, next subtask, gripper point) from ECoT-annotated shards, in the
    LLaVA layout a CorpusEntry mixes in as auxiliary vision-language data (`ervla.data.vqa`)."""

    corpora: tyro.conf.Positional[tuple[str, ...]]  # annotated shard folders (`ervla corpus build`)
    out: Path  # VQA folder to write (vqa.json + images/; replaced atomically when it exists)
    name: str = "ecot-vqa"  # corpus label in logs and metrics
    every: int = 5  # one record per `every`-th frame (its annotated ones); 1 = every annotated frame
    views: tuple[str, ...] = ()  # cameras whose images each record holds; () = each corpus's


@dataclass(frozen=True)
class CorpusArgs:
    """Training shards: `ervla corpus build DATASET --out DIR`, `ervla corpus info DIR`, and
    `ervla corpus vqa SHARDS --out DIR` (embodied VQA from their annotations)."""

    command: tyro.conf.OmitArgPrefixes[  # what to do with shards
        Annotated[CorpusBuildArgs, tyro.conf.subcommand("build")]
        | Annotated[CorpusInfoArgs, tyro.conf.subcommand("info")]
        | Annotated[CorpusVqaArgs, tyro.conf.subcommand("vqa")]
    ]


def run_corpus(args: CorpusArgs) -> int:
    """Dispatch `ervla corpus ...`; returns the exit code."""
    if isinstance(args.command, CorpusInfoArgs):
        return run_corpus_info(args.command)
    if isinstance(args.command, CorpusVqaArgs):
        from ervla.data.vqa import build_ecot_vqa

        a = args.command
        counts = build_ecot_vqa(a.corpora, a.out, name=a.name, every=a.every, views=a.views or None)
        n_rec, n_s, n_ann = counts["records"], counts["samples"], counts["annotated"]
        print(f"{a.out}: {n_rec} records, {n_s} VQA samples from {n_ann} annotated frames; mix it in "
              f"with CorpusEntry('{a.name}', '{a.out}', weight)")  # fmt: skip
        return 0
    return run_corpus_build(args.command)


def run_corpus_info(args: CorpusInfoArgs) -> int:
    """Print the corpus summary (stdout); exit code 0."""
    from rich.console import Console
    from rich.table import Table

    from ervla.data.corpus import Corpus

    c = Corpus(args.corpus)
    table = Table(title=f"corpus {c.meta['name']!r} ({args.corpus})", show_header=False)
    rows = {
        "episodes": c.meta["num_episodes"],
        "frames": c.meta["num_frames"],
        "views": ", ".join(c.meta["views"]),
        "action / state width": f"{c.meta['action_dim']} / {c.meta['state_dim']}",
        "state rotation": c.meta.get("state_rotation"),
        "shards": len(c.meta["shards"]),
        "image format": c.meta.get("image_format"),
    }
    for k, v in rows.items():
        table.add_row(k, str(v))
    Console().print(table)
    return 0


def annotations_dir(args: CorpusBuildArgs) -> Path | None:
    """The annotation folder to join, or None (explicit one must exist)."""
    if args.no_annotations:
        return None
    if args.annotations is not None:
        if not args.annotations.is_dir():
            raise FileNotFoundError(
                f"--annotations {args.annotations} does not exist; run `ervla annotate {args.dataset}` "
                "first, or pass --no-annotations"
            )
        return args.annotations
    default = args.dataset / DEFAULT_ANNOTATIONS
    return default if default.is_dir() else None


def plan_sources(ann_dir: Path) -> dict[str, int]:
    """Episodes per plan provenance of an annotation folder: {"vlm": n, "rule": n, "fallback": n} (a rule
    planner wrote "rule" and "fallback" plans, the latter after a VLM failed); "unknown" for episode files
    written before provenance was recorded."""
    from collections import Counter

    from ervla.annotate.schema import iter_documents

    return dict(Counter((d.get("plan") or {}).get("source") or "unknown" for d in iter_documents(ann_dir)))


def check_out(args: CorpusBuildArgs) -> None:
    """Refuse an --out that exists and is not empty unless --overwrite (as `ervla eval --out` does): a
    rebuild used to replace a corpus silently, the demo's included (under another name)."""
    out = args.out
    if args.overwrite or not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    what = (
        "a corpus (corpus.json)" if (out / "corpus.json").is_file() else "files" if out.is_dir() else "a file"
    )
    raise FileExistsError(
        f"--out {out} already holds {what}; pass --overwrite to replace it (the new shards replace it only "
        "once complete), or choose another --out"
    )


def run_corpus_build(args: CorpusBuildArgs) -> int:
    """Build the shards; returns the exit code."""
    from ervla.annotate.schema import load_annotations
    from ervla.data.corpus import convert_dataset

    if not args.dataset.exists():
        raise FileNotFoundError(f"DATASET {args.dataset} does not exist; give a LeRobot folder or HDF5 file")
    check_out(args)  # before any work; again under the folder's lock below
    ann_dir = annotations_dir(args)
    annotations = load_annotations(ann_dir, by="id") if ann_dir is not None else None
    source = {}
    if ann_dir is not None:  # annotations join by (episode_id, frame): they must be of these very episodes
        from ervla.annotate.provenance import annotations_digest, check_annotations_match
        from ervla.annotate.schema import annotation_fingerprints
        from ervla.data.source import open_source

        recorded = annotation_fingerprints(ann_dir)
        check_annotations_match(open_source(args.dataset, args.spec), recorded, ann_dir, args.dataset)
        source["annotations_fingerprint"] = annotations_digest(ann_dir)
        source["plan_sources"] = plan_sources(ann_dir)  # who wrote the plans: flagged at train start
    if annotations is None:
        logger.warning(
            "no annotations for %s (run `ervla annotate %s` first for CoT); shards carry actions only",
            args.dataset,
            args.dataset,
        )
    name = args.name or args.dataset.stem
    kwargs: dict = {"annotations": annotations, "image_format": args.image_format, "source": source}
    kwargs["state_rotation"] = args.state_rotation
    if args.views:
        kwargs["views"] = args.views
    # one writer per shard folder: two builds there would race on its temporary and its final rename
    with output_lock(args.out, "ervla corpus build", flag="--out"):
        check_out(args)  # another build may have finished there since the first check
        out = convert_dataset(
            args.dataset, str(args.out), name, spec=args.spec, skip_invalid=args.skip_invalid, **kwargs
        )
        if args.push_to_hub:
            from ervla.hub import push

            msg = f"ervla corpus {name}"
            logger.info("pushed to %s", push(out, args.push_to_hub, "dataset", message=msg))
    n = len(annotations) if annotations else 0
    logger.info(
        "corpus %r written to %s (%d annotated frames); train with: ervla train --corpus %s",
        name,
        out,
        n,
        out,
    )
    return 0
