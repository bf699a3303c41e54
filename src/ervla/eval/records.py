"""What an evaluation folder keeps so a killed run resumes and never mixes configs: one record file per
finished episode (written atomically), keyed by its job (place, task, seed, setting) and the digest of the
settings and the acting policy's identity (checkpoint fingerprint, PolicyConfig, embodiment). Every
benchmark's records use these keys (the tabletop runner, LIBERO, LIBERO-Plus)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ervla.eval.config import EpisodeRecord, EvalConfig
from ervla.io_utils import atomic_write_json, read_json_object
from ervla.policy.protocol import is_policy

log = logging.getLogger(__name__)


RECORD_NAME = re.compile(r"episode-(\d+)\.json")  # one finished episode's record file (job index)


def record_file(folder: Path, index: int) -> Path:
    """Where job `index`'s record lives in a record folder."""
    return Path(folder) / f"episode-{index:06d}.json"


def settings_digest(settings: Mapping[str, Any]) -> str:
    """A short hash of the settings that change an episode (the key every recorded episode carries)."""
    conf = json.dumps(dict(settings), sort_keys=True, default=str)
    return hashlib.sha256(conf.encode()).hexdigest()[:16]


def record_settings(cfg: EvalConfig, policy: Mapping[str, Any]) -> dict[str, Any]:
    """Every setting of `cfg` that changes an episode (the progress bar does not) and the acting policy
    (`policy_identity` / `checkpoint_identity`), as the digest hashes them."""
    d = cfg.to_dict()
    if not d["latency_ms"]:  # as before the field existed
        del d["latency_ms"]
    return d | {"progress": None, "policy": dict(policy)}


def config_digest(cfg: EvalConfig, policy: Mapping[str, Any]) -> str:
    """`settings_digest` of a tabletop `EvalConfig` run by `policy` (its identity)."""
    return settings_digest(record_settings(cfg, policy))


def policy_identity(policy: Any) -> dict[str, Any]:
    """Which policy acts, as a record key holds it: a checkpoint policy's fingerprint, PolicyConfig and
    embodiment (`checkpoint_identity` gives the same from the folder alone); else the class or factory's
    qualified name (the scripted expert, `ExpertPolicy`)."""
    cfg = getattr(policy, "cfg", None)
    if is_policy(policy) and dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return _identity(type(policy).__name__, getattr(policy, "fingerprint", None), cfg,
                         getattr(policy, "embodiment", None), getattr(policy, "source", None))  # fmt: skip
    kind = policy if callable(policy) and hasattr(policy, "__qualname__") else type(policy)
    return {"policy": f"{kind.__module__}.{kind.__qualname__}"}


def _identity(kind: str, fingerprint: str | None, cfg: Any, embodiment: str | None, source: Any) -> dict:
    conf = {k: v for k, v in asdict(cfg).items() if k != "compile"}  # compile changes no action
    out = {"policy": kind, "fingerprint": fingerprint, "config": conf, "embodiment": embodiment}
    if fingerprint is None:  # a policy built in memory: its folder (if any) is all that names it
        out["source"] = str(source)
    return out


def checkpoint_identity(folder: str | Path, cfg: Any, embodiment: str | None = None) -> dict[str, Any]:
    """`policy_identity(ErvlaPolicy.load(folder, cfg=cfg, embodiment=embodiment))` from the folder's small
    files alone, no weights loaded (the Ray driver's: its workers load the policy): the fingerprint its
    manifest lists (`checkpoint_fingerprint`) and the embodiment the loader would pick."""
    folder = Path(folder)
    return _identity("ErvlaPolicy", checkpoint_fingerprint(folder), cfg, _embodiment_of(folder, embodiment),
                     folder)  # fmt: skip


def checkpoint_fingerprint(folder: str | Path) -> str:
    """The fingerprint a load of `folder` gives it (`ervla.integrity.verify_manifest`'s: over the sha256
    its manifest lists; the loading worker checks the files against them), without hashing the weights;
    a folder without a readable manifest: computed over its files as they are (`build_manifest`)."""
    from ervla.integrity import MANIFEST_FILE, build_manifest, fingerprint_of

    try:
        files = json.loads((Path(folder) / MANIFEST_FILE).read_text())["files"]
        return fingerprint_of({rel: e["sha256"] for rel, e in files.items()})
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return build_manifest(folder)["fingerprint"]


def _embodiment_of(folder: Path, embodiment: str | None) -> str:
    """The embodiment `ervla.policy.artifact.read_policy_folder` acts as: the one asked for, policy.json's,
    embodiments.json's default, or (a folder of one unnamed embodiment) its observation's or "default"."""
    from ervla.data.embodiments import DEFAULT_EMBODIMENT, EMBODIMENTS_FILE

    if embodiment:
        return embodiment
    meta = read_json_object(folder / "policy.json")
    if meta.get("embodiment"):
        return str(meta["embodiment"])
    if (folder / EMBODIMENTS_FILE).is_file():
        return str(read_json_object(folder / EMBODIMENTS_FILE).get("default"))
    obs = meta.get("observation")
    return str((obs.get("embodiment") if isinstance(obs, dict) else None) or DEFAULT_EMBODIMENT)


def jobs_key(jobs: list[tuple[str, Any, int]], index: int, digest: str) -> dict[str, Any]:
    """What makes a recorded episode job `index` of a tabletop job list (`EvalConfig.jobs`): its place,
    task, seed, setting and the config's digest (`job_key`)."""
    setting, spec, seed = jobs[index]
    return job_key(index, spec.task_id, seed, setting, digest)


def job_key(index: int, task_id: str, seed: int, setting: str, digest: str) -> dict[str, Any]:
    """The key of one recorded episode (every benchmark's): its place in the job list, its task, seed and
    setting, and the digest of the settings it ran under (`settings_digest`)."""
    return {"index": index, "task_id": task_id, "seed": seed, "setting": setting, "config": digest}


def write_episode_record(
    folder: Path, key: Mapping[str, Any], record: EpisodeRecord, settings: Mapping[str, Any] | None = None
) -> None:
    """Write one finished episode's record at once (atomically; `key` from `job_key`). `settings`, the
    dict behind the key's digest, is stored beside it so a refusal can name the settings that differ."""
    entry: dict[str, Any] = {"job": dict(key), "record": record.to_dict()}
    if settings is not None:
        entry["settings"] = json.loads(json.dumps(dict(settings), default=str))
    atomic_write_json(record_file(folder, int(key["index"])), entry)


def read_episode_records(
    folder: Path, keys: Sequence[Mapping[str, Any]], settings: Mapping[str, Any] | None = None
) -> list[EpisodeRecord | None]:
    """The records a killed evaluation left in `folder`, by job (None where an episode has to run).

    Every record file there must be one of `keys` (this evaluation's jobs, `job_key`): one written under
    other settings, another task list or seed is a ValueError naming the file, the folder, what differs and
    the fix, so episodes of two configs are never mixed into one report."""
    folder = Path(folder)
    out: list[EpisodeRecord | None] = [None] * len(keys)
    if not folder.is_dir():
        return out
    for f in sorted(folder.iterdir()):
        m = RECORD_NAME.fullmatch(f.name)
        if m is None:
            continue
        i, entry = int(m.group(1)), json.loads(f.read_text())
        if i >= len(keys) or entry.get("job") != dict(keys[i]):
            why = _mismatch(entry, keys[i] if i < len(keys) else None, settings, len(keys))
            raise ValueError(
                f"{f} records another evaluation ({why}): the record folder {folder} was written under "
                "another config and is not mixed into this one; rerun with that config to continue it, "
                "use another --out, or --overwrite to start this one afresh (its episodes are then deleted)"
            )
        out[i] = EpisodeRecord(**entry["record"])
    done = sum(r is not None for r in out)
    if done == len(keys):  # a cache hit, or the merge of workers' records: nothing is resumed
        log.info("all %d episodes already recorded in %s", done, folder)
    elif done:
        log.info("resuming: %d of %d episodes already recorded in %s", done, len(keys), folder)
    return out


def _mismatch(
    entry: Mapping[str, Any], key: Mapping[str, Any] | None, settings: Mapping[str, Any] | None, n: int
) -> str:
    """What differs between a record file and this evaluation's job, in words."""
    job = entry.get("job") or {}
    if key is None:
        return f"job {job.get('index')} of {job.get('task_id')}, beyond this evaluation's {n} episodes"
    theirs = entry.get("settings")
    if isinstance(theirs, Mapping) and settings is not None and job.get("config") != key.get("config"):
        ours = json.loads(json.dumps(dict(settings), default=str))
        old = "policy" in ours and "policy" not in theirs  # written before the key held the policy
        a, b = _flat({k: v for k, v in theirs.items() if k != "policy" or not old}), _flat(ours)
        diff = [
            f"{k} {json.dumps(a.get(k))} there, {json.dumps(b.get(k))} here"
            for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k) and not (old and k.startswith("policy."))
        ]
        if old:  # which checkpoint ran those episodes is unknown: they cannot be trusted to be this one's
            diff.insert(0, "written before a record named its policy (checkpoint fingerprint and policy "
                           "settings), so the checkpoint it ran is unknown")  # fmt: skip
        if diff:
            return "; ".join(diff[:4]) + (f"; and {len(diff) - 4} more" if len(diff) > 4 else "")
    diff = [f"{k} {job.get(k)!r} there, {key.get(k)!r} here" for k in key if job.get(k) != key.get(k)]
    return "another config, task or seed: " + "; ".join(diff)


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested settings as dotted keys ("policy.config.noise_scale"), so a difference names its field."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            out |= _flat(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def recorded_episodes(
    folder: Path, jobs: list[tuple[str, Any, int]], cfg: EvalConfig, policy: Mapping[str, Any]
) -> list[EpisodeRecord | None]:
    """The records a killed tabletop evaluation of `policy` (its identity, `policy_identity`) left in
    `folder` (None where an episode has to run)."""
    settings = record_settings(cfg, policy)
    digest = settings_digest(settings)  # once, not per episode
    return read_episode_records(folder, [jobs_key(jobs, i, digest) for i in range(len(jobs))], settings)
