"""The embedded (tabletop) benchmark's standard protocol, defined once, and the protocol record every
tabletop report and study result carries.

    record = tabletop_protocol(cfg, policy)      # an EvalConfig and the policy that ran it
    record["standard"], record["deviations"]     # True and [], or False and each departure in words
    print(protocol_line(record))                 # "protocol: standard (...)" or "protocol: NOT ...: ..."

The standard (`STANDARD`, docs/evaluation.md states it): every task of both families and all four tiers (the
paper's real-world suite: drawer and clearing x basic / distractors / semantic / long-horizon), 10 episodes
per task from episode seed 0, no perturbation, randomized layouts (spread 1), 128 x 128 cameras, the whole
chunk executed per query by the broker, no simulated delay, the env's step budget with the 50-step stall
rule, each task's own instruction, and the policy as the paper runs ERVLA: the DiT flow head in /no_cot
(the paper's "efficient setting without mandatory test-time CoT decoding"), noise scale 1, 10 Euler steps
(pi0's / openpi's), neither gripper snapping nor action clipping (the paper and openpi do neither).

What is recorded beside the comparison: the resolved task count and tiers, the seed range, the checkpoint
folder and its fingerprint (`ervla.integrity`), and where the snapping / clipping setting came from (the
paper's behaviour, the checkpoint recipe's own default, e.g. the CPU recipes', or a flag that overrode it).
LIBERO and LIBERO-Plus have their own standards and records (`ervla.eval.libero.protocol`, `.plus`);
`benchmark_protocol(record, policy)` adds the same policy fields, fingerprint and deviations to them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ervla.io_utils import read_json_object

BENCHMARK = "tabletop"


@dataclass(frozen=True)
class TabletopProtocol:
    """Every setting of a tabletop evaluation that changes its number; `STANDARD` holds the standard ones.
    Policy fields are None where they do not apply (the scripted expert, the AR model's FAST tokens)."""

    tasks: str = "all"  # task selector; the standard: every task (2 families x 4 tiers x 5 tasks)
    episodes: int = 10  # episodes per task and perturbation setting
    seed: int = 0  # first episode seed
    # how the tasks share the seeds out (`EvalConfig.task_seeds`): "distinct" blocks of `episodes` per task;
    # "shared" = every task seed + j (one layout per seed for all tasks; records before the field)
    task_seeds: str = "distinct"
    perturbations: str = ""  # "" = none; settings of a sweep joined by ";"
    layout_spread: float = 1.0  # object placement: 1 randomized layouts, 0 one fixed layout per task
    max_steps: Any = None  # step budget: None = the env's own per episode; an int or {tier: steps}
    stall_steps: int = 50  # early stop after this many steps without progress or motion (0 = never)
    image_size: tuple[int, int] = (128, 128)  # (H, W) of the rendered cameras
    execute_steps: int | None = None  # actions executed per query; None = the whole chunk
    executor: str = "broker"  # how chunks become per-step actions (`ervla_client.executor`)
    latency_ms: float = 0.0  # simulated inference delay
    instructions: str = "own"  # "own" or the instruction-shuffled control
    head: str | None = "flow"  # the action head: the DiT's flow chunk (the paper's ERVLA acts with it)
    mode: str | None = "no_cot"  # reasoning mode: the paper reports /no_cot
    noise_scale: float | None = 1.0  # flow sampling noise: 1 = a sample of the learned distribution
    noise_draw: str | None = "chunk"  # when the flow noise is drawn: "chunk" a fresh draw per query (pi0's)
    euler_steps: int | None = 10  # Euler steps of the flow sampler (pi0 / openpi: 10)
    snap_binary: bool | None = False  # gripper snapping: not in the paper nor openpi
    clip_actions: bool | None = False  # action clipping to the training limits: not in the paper nor openpi

    def deviations(self) -> list[str]:
        """How this protocol departs from `STANDARD`, in words; [] = the standard protocol."""
        s, out = STANDARD, []
        ids, all_ids = _task_ids(self.tasks), _task_ids(s.tasks)
        if ids != all_ids:
            out.append(f"tasks {self.tasks} ({len(ids)} of the {len(all_ids)} tasks; standard: all)")
        if self.episodes != s.episodes:
            out.append(f"{self.episodes} episodes per task (standard {s.episodes})")
        if self.seed != s.seed:
            out.append(f"episode seeds from {self.seed} (standard from {s.seed})")
        if self.task_seeds != s.task_seeds:
            out.append(
                f"{self.task_seeds} episode seeds across tasks (standard {s.task_seeds}: a range per task)"
            )
        if self.perturbations:
            out.append(f"perturbations {self.perturbations} (standard: none)")
        if self.layout_spread != s.layout_spread:
            out.append(f"layout spread {self.layout_spread:g} (standard {s.layout_spread:g}, randomized)")
        if self.max_steps is not None:
            out.append(f"step budget {_budget(self.max_steps)} (standard: the env's own)")
        if self.stall_steps != s.stall_steps:
            out.append(f"stall rule {self.stall_steps} steps (standard {s.stall_steps})")
        if tuple(self.image_size) != s.image_size:
            out.append(f"{self.image_size[0]} x {self.image_size[1]} px cameras (standard 128 x 128)")
        if self.execute_steps != s.execute_steps:
            out.append(f"{self.execute_steps} actions executed per query (standard: the whole chunk)")
        if self.executor != s.executor:
            out.append(f"executor {self.executor} (standard {s.executor})")
        if self.latency_ms != s.latency_ms:
            out.append(f"simulated delay {self.latency_ms:g} ms (standard none)")
        if self.instructions != s.instructions:
            out.append(f"instructions {self.instructions} (standard: each task's own)")
        return out + policy_deviations({k: getattr(self, k) for k in _POLICY_FIELDS})

    def to_dict(self) -> dict:
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        d["max_steps"] = dict(self.max_steps) if isinstance(self.max_steps, Mapping) else self.max_steps
        return d


STANDARD = TabletopProtocol()  # the embedded benchmark's standard protocol: the one place it is defined


def policy_deviations(acting: Mapping[str, Any]) -> list[str]:
    """How a policy's acting settings depart from the paper's (the standard of every benchmark here: the
    flow head in no_cot, noise 1, 10 Euler steps, no snapping or clipping); None fields do not apply."""
    out = []
    checks = (
        ("head", "{} head (standard: the DiT flow head)"),
        ("mode", "mode {} (standard no_cot)"),
        ("noise_scale", "noise scale {:g} (standard 1)"),
        ("noise_draw", "flow noise drawn once per {} (standard: a fresh draw per chunk)"),
        ("euler_steps", "{} Euler steps (standard 10)"),
    )
    for name, text in checks:
        value = acting.get(name)
        if value is not None and value != getattr(STANDARD, name):
            out.append(text.format(value))
    for name, what in (("snap_binary", "gripper snapping"), ("clip_actions", "action clipping")):
        if acting.get(name):
            out.append(f"{what} on (standard off: the paper and openpi do neither)")
    return out


def _task_ids(selector: str) -> frozenset[str]:
    from ervla.envs.tabletop.tasks import resolve_tasks

    names = [n.strip() for n in selector.split(",") if n.strip()]
    return frozenset(t.task_id for n in names for t in resolve_tasks(n))


def _budget(max_steps: Any) -> str:
    if isinstance(max_steps, Mapping):
        return ",".join(f"{k}={v}" for k, v in max_steps.items())
    return str(max_steps)


def _head(cfg: Any) -> str:
    """'flow' or 'choice' of a PolicyConfig (its `head`, or the older `use_choice` flag)."""
    head = getattr(cfg, "head", None)
    if isinstance(head, str):
        return head
    return "choice" if getattr(cfg, "use_choice", False) else "flow"


def acting_settings(policy: Any) -> dict | None:
    """What a checkpoint policy acts with (head, mode, noise scale, Euler steps, snapping, clipping, model
    type), read from the policy after every override; None for a policy without a PolicyConfig (the scripted
    expert, a factory)."""
    cfg = getattr(policy, "cfg", None)
    if cfg is None or not hasattr(cfg, "mode"):
        return None
    model_cfg = getattr(getattr(policy, "model", None), "cfg", None)
    model_type = getattr(model_cfg, "model_type", "ervla")
    flow = getattr(model_cfg, "flow", None)
    return settings_of(
        {"mode": cfg.mode, "noise_scale": cfg.noise_scale, "num_steps": cfg.num_steps,
         "noise_draw": getattr(cfg, "noise_draw", "chunk"),
         "snap_binary": cfg.snap_binary, "clip_actions": cfg.clip_actions},
        head=_head(cfg), model_type=model_type, model_steps=getattr(flow, "num_steps", None),
    )  # fmt: skip


def settings_of(
    policy: Mapping[str, Any], head: str, model_type: str = "ervla", model_steps: int | None = None
) -> dict:
    """The acting settings of a PolicyConfig's fields (`policy`: mode, noise_scale, num_steps, snap_binary,
    clip_actions); the head's flow settings are None where no flow is sampled (choice head, AR model)."""
    ar = model_type == "ar_fast"
    flow = head == "flow" and not ar
    steps = policy.get("num_steps") or model_steps
    return {
        "model_type": model_type,
        "head": "fast tokens" if ar else head,
        "mode": policy.get("mode", "no_cot"),
        "noise_scale": float(policy.get("noise_scale", 1.0)) if flow else None,
        "noise_draw": str(policy.get("noise_draw", "chunk")) if flow else None,
        "euler_steps": int(steps) if flow and steps else None,
        "snap_binary": bool(policy.get("snap_binary")),
        "clip_actions": bool(policy.get("clip_actions")),
    }


def checkpoint_facts(folder: str | Path | None, fingerprint: str | None = None) -> dict:
    """The checkpoint's folder, fingerprint (its manifest's when not given) and the snapping / clipping its
    policy.json saved (what acts unless a flag overrides it; None when unreadable)."""
    if folder is None:
        return {"checkpoint": None, "fingerprint": fingerprint, "saved": None}
    folder = Path(folder)
    saved, policy = None, read_json_object(folder / "policy.json").get("policy")
    if isinstance(policy, Mapping):
        saved = {k: bool(policy.get(k)) for k in ("snap_binary", "clip_actions")}
    if fingerprint is None:
        fingerprint = read_json_object(folder / "ervla_manifest.json").get("fingerprint")
    return {"checkpoint": str(folder), "fingerprint": fingerprint, "saved": saved}


def saved_settings(folder: str | Path, mode: str, noise_scale: float, head: str) -> dict:
    """The acting settings of a checkpoint folder loaded with these overrides, read from its files alone
    (policy.json, ervla_config.json): what `ErvlaPolicy.load(folder, cfg=replace(read_saved_config(folder),
    mode=..., noise_scale=..., head=...))` acts with, without loading the model."""
    folder = Path(folder)
    policy = dict(read_json_object(folder / "policy.json").get("policy") or {})
    model = read_json_object(folder / "ervla_config.json")
    policy.update(mode=mode, noise_scale=noise_scale)
    flow = model.get("flow") if isinstance(model.get("flow"), Mapping) else {}
    return settings_of(policy, head, str(model.get("model_type", "ervla")), flow.get("num_steps"))


def post_processing_source(acting: Mapping[str, Any] | None, saved: Mapping[str, bool] | None) -> str:
    """Where the snapping / clipping in force came from, in words: the paper's behaviour, the checkpoint
    recipe's own default, or a flag that overrode what the checkpoint saved."""
    if acting is None:
        return "none (not a checkpoint policy)"
    on = [w for k, w in (("snap_binary", "snapping"), ("clip_actions", "clipping")) if acting[k]]
    now = {k: bool(acting[k]) for k in ("snap_binary", "clip_actions")}
    if saved is not None and now != dict(saved):
        was = ", ".join(f"{k}={v}" for k, v in saved.items())
        return (
            f"set by flag: {' and '.join(on) or 'neither snapping nor clipping'} (the checkpoint saved {was})"
        )
    if not on:
        return "the paper's: neither snapping nor clipping"
    return f"the checkpoint recipe's own: {' and '.join(on)} (e.g. the CPU recipes; the paper does neither)"


def protocol_record(cfg: Any, acting: Mapping[str, Any] | None, checkpoint: Mapping[str, Any] | None) -> dict:
    """The protocol record of a tabletop evaluation: `cfg` an `EvalConfig` (or anything with its fields),
    `acting` the policy's settings (`acting_settings`; None for the scripted expert), `checkpoint` its
    `checkpoint_facts` -> {"benchmark", every TabletopProtocol field, "task_count", "tiers", "seeds",
    "checkpoint", "fingerprint", "post_processing", "standard", "deviations"}."""
    from ervla.envs.tabletop.tasks import TIERS, resolve_tasks

    policy = dict(acting) if acting is not None else dict.fromkeys(_POLICY_FIELDS)
    if "noise_draw" not in policy:  # settings written before the field: a draw per chunk was the only one
        policy["noise_draw"] = "chunk" if policy.get("noise_scale") is not None else None
    proto = TabletopProtocol(
        tasks=cfg.tasks, episodes=cfg.episodes, seed=cfg.seed, perturbations=cfg.perturbations,
        task_seeds=getattr(cfg, "task_seeds", "shared"),
        layout_spread=float(cfg.layout_spread), max_steps=cfg.max_steps, stall_steps=cfg.stall_steps,
        image_size=tuple(cfg.image_size), execute_steps=cfg.execute_steps, executor=cfg.executor,
        latency_ms=float(cfg.latency_ms), instructions=cfg.instructions,
        **{k: policy[k] for k in _POLICY_FIELDS},
    )  # fmt: skip
    specs = {t.task_id: t for n in cfg.tasks.split(",") if n.strip() for t in resolve_tasks(n.strip())}
    dev = proto.deviations()
    ck = dict(checkpoint or {})
    return {
        "benchmark": BENCHMARK,
        **proto.to_dict(),
        "model_type": policy.get("model_type"),
        "task_count": len(specs),
        "tiers": [t for t in TIERS if any(s.tier == t for s in specs.values())],
        "seeds": seed_range(cfg.seed, cfg.episodes, getattr(cfg, "task_seeds", "shared"), len(specs)),
        "checkpoint": ck.get("checkpoint"),
        "fingerprint": ck.get("fingerprint"),
        "post_processing": post_processing_source(acting, ck.get("saved")),
        "standard": not dev,
        "deviations": dev,
    }


def seed_range(seed: int, episodes: int, task_seeds: str, tasks: int) -> str:
    """The episode seeds an evaluation ran, in words: '100-109' (shared by every task) or '100-149'
    (distinct: a block of `episodes` per task)."""
    last = seed + episodes * (tasks if task_seeds == "distinct" else 1) - 1
    return f"{seed}-{last}" + (f" ({episodes} per task)" if task_seeds == "distinct" and tasks > 1 else "")


_POLICY_FIELDS = ("head", "mode", "noise_scale", "noise_draw", "euler_steps", "snap_binary", "clip_actions")


def with_policy(
    record: Mapping[str, Any], acting: Mapping[str, Any] | None, checkpoint: Mapping[str, Any] | None
) -> dict:
    """Another benchmark's protocol record (LIBERO's `LiberoEvalConfig.protocol()`, LIBERO-Plus's) with the
    policy's acting settings, the checkpoint's facts and the policy's deviations added; `acting` None (the
    scripted expert, a factory): the policy fields are None and add no deviation."""
    act, ck = dict(acting or {}), dict(checkpoint or {})
    dev = [*record.get("deviations", []), *policy_deviations(act)]
    return {
        **record,
        **{k: act.get(k) for k in (*_POLICY_FIELDS, "model_type")},
        "checkpoint": ck.get("checkpoint"),
        "fingerprint": ck.get("fingerprint"),
        "post_processing": post_processing_source(acting, ck.get("saved")),
        "standard": bool(record.get("standard")) and not dev,
        "deviations": dev,
    }


def benchmark_protocol(record: Mapping[str, Any], policy: Any) -> dict:
    """`with_policy` of another benchmark's own record and the policy that ran it (a loaded ErvlaPolicy:
    its acting settings after every flag, its folder and fingerprint; the expert or a factory: none)."""
    acting = acting_settings(policy)
    facts = None
    if acting is not None:
        facts = checkpoint_facts(getattr(policy, "source", None), getattr(policy, "fingerprint", None))
    return with_policy(record, acting, facts)


def tabletop_protocol(cfg: Any, policy: Any) -> dict:
    """`protocol_record` of an evaluation of `policy` (a loaded ErvlaPolicy, or the expert / a factory)."""
    acting = acting_settings(policy)
    facts = None
    if acting is not None:
        facts = checkpoint_facts(getattr(policy, "source", None), getattr(policy, "fingerprint", None))
    return protocol_record(cfg, acting, facts)


def protocol_line(record: Mapping[str, Any]) -> str:
    """'protocol: standard (...)' or 'protocol: NOT the embedded benchmark's standard: ...; ...' (LIBERO's
    and LIBERO-Plus's records: their own standard)."""
    bench = record.get("benchmark", BENCHMARK)
    if bench != BENCHMARK:
        if record.get("standard"):
            policy = ", the paper's policy settings" if record.get("head") is not None else ""
            return f"protocol: standard ({bench}'s{policy})"
        return f"protocol: NOT {bench}'s standard: " + "; ".join(record.get("deviations", []))
    if record.get("standard"):
        return (
            f"protocol: standard (tabletop: {record.get('task_count')} tasks, {record.get('episodes')} "
            f"episodes per task, seeds {record.get('seeds')}, flow head, no_cot, no snapping or clipping)"
        )
    return "protocol: NOT the embedded benchmark's standard: " + "; ".join(record.get("deviations", []))


def merged_deviations(records: list[Mapping[str, Any]]) -> list[str]:
    """The deviations of several evaluations (a study's), each once, in first-seen order."""
    return list(dict.fromkeys(d for r in records for d in r.get("deviations", [])))
