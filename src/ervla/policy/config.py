"""`PolicyConfig`: how a policy acts (mode, sampler, head, guards), validated where it is built.

Modes (`PolicyConfig.mode`, the paper's test-time reasoning dropout):
  "no_cot"     the default: a /no_cot prompt, no text generation; one backbone pass, then Euler steps.
  "cot"        generate the CoT first (greedy, up to `</cot>`), then act on the /cot prompt holding it.
  "refresh=k"  generate the CoT on calls 0, k, 2k, ... and reuse the last one in between ("cot" = k of 1).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, Literal

MODES = ("no_cot", "cot", "refresh=k")  # the mode families; a model trained without CoT has "no_cot" only
# ASCII digits only: str.isdigit() also accepts "²" (int() then fails) and "٣" (int() reads 3)
_REFRESH = re.compile(r"refresh=([0-9]{1,6})")
HEADS = (
    "flow",
    "choice",
)  # the DiT's flow chunk, or the choice branch's best-scored candidate (model.choice)
# a CoT given to act on (`ErvlaPolicy.check_cot`) longer than this is refused before it is tokenized (a full
# ECoT with trajectories in three views runs to a few thousand characters; max_cot_tokens is the real cap)
MAX_COT_CHARS = 16_000
NOISE_DRAWS = ("chunk", "episode")  # PolicyConfig.noise_draw: a fresh flow noise per call, or one per episode


@dataclass(frozen=True)
class PolicyConfig:
    """How `ErvlaPolicy.infer` acts; none of it changes the checkpoint."""

    mode: str = "no_cot"  # "no_cot" | "cot" | "refresh=k" (see the module docstring)
    num_steps: int | None = None  # Euler steps; None = the checkpoint's flow.num_steps
    # flow sampling temperature: the initial noise is noise_scale * N(0, I). 1 = a sample of the learned
    # distribution (pi0's); 0 = the deterministic ODE from the noise mean, which drops the sample's spread
    # (measured on the randomized CPU target: open-loop 8.4 -> 4.9 mm/step, see docs/results/learning.md)
    noise_scale: float = 1.0
    # when the flow's initial noise is drawn: "chunk" = a fresh draw at every call (pi0's / openpi's);
    # "episode" = one draw per episode, reused by every call, so each chunk is still a sample of the
    # learned distribution but consecutive chunks follow one hypothesis instead of a random walk of
    # independent ones (a closed loop pays for every independent draw: docs/results/learning.md)
    noise_draw: Literal["chunk", "episode"] = "chunk"
    max_cot_tokens: int = 512  # generation cap for the CoT text
    min_cot_tokens: int = 0  # force at least this many CoT tokens (benchmarks at the paper's lengths)
    seed: int | None = 0  # noise seed of the policy's generator; None = a random seed
    # the action head whose chunk `infer` returns: "flow" (the DiT's, the paper's ERVLA) or "choice" (the
    # choice branch's best-scored candidate; the model must have one: `model.choice`, `--head choice`)
    head: Literal["flow", "choice"] = "flow"
    clip_actions: bool = True  # clip chunks to the stored ActionLimits (False = explicitly off)
    # snap dims the training data only ever held at two values (a gripper's open/close command) to the
    # nearer of the two: a flow sample of -0.75 for "open" half-closes a real gripper (see `binary_dims`)
    snap_binary: bool = True
    # opt-in fast path: torch.compile the DiT's Euler-step velocity calls (`ERVLA.compile_dit`); eager on a
    # compile failure, with one warning. Measured in benchmarks/inference.py (docs/results/benchmarks.md)
    compile: bool = False

    def __post_init__(self) -> None:
        self.refresh_every  # noqa: B018 -- validates mode
        if self.head not in HEADS:
            shown = repr(self.head) if len(repr(self.head)) <= 40 else repr(self.head)[:37] + "..."
            raise ValueError(f"policy.head={shown}; use 'flow' or 'choice'")
        if self.num_steps is not None and self.num_steps < 1:
            raise ValueError(f"policy.num_steps={self.num_steps}; use None or at least 1")
        if not (math.isfinite(self.noise_scale) and self.noise_scale >= 0):
            raise ValueError(
                f"policy.noise_scale={self.noise_scale}; use a finite value >= 0 "
                "(1 = a sample, 0 = deterministic)"
            )
        if self.noise_draw not in NOISE_DRAWS:
            shown = (
                repr(self.noise_draw)
                if len(repr(self.noise_draw)) <= 40
                else repr(self.noise_draw)[:37] + "..."
            )
            raise ValueError(f"policy.noise_draw={shown}; use 'chunk' (a draw per call) or 'episode'")
        if not 0 <= self.min_cot_tokens <= self.max_cot_tokens:
            raise ValueError(
                f"policy.min_cot_tokens={self.min_cot_tokens} must be in [0, max_cot_tokens="
                f"{self.max_cot_tokens}]"
            )

    @property
    def refresh_every(self) -> int | None:
        """None for no_cot, k for refresh=k, 1 for cot."""
        return refresh_every(self.mode)

    @classmethod
    def from_saved(cls, d: Any, where: str) -> PolicyConfig:
        """policy.json's "policy" entry; one written before `head` holds `use_choice` (true = "choice").
        A ValueError naming `where` for anything else than the fields."""
        if not isinstance(d, Mapping):
            raise ValueError(f"{where}: 'policy' must be a JSON object, got {type(d).__name__}")
        kw = dict(d)
        if "use_choice" in kw:  # the older name of the head
            old = kw.pop("use_choice")
            if not isinstance(old, bool):
                raise ValueError(f"{where}: policy.use_choice={old!r}; use true or false (or head instead)")
            head = "choice" if old else "flow"
            if kw.get("head", head) != head:
                raise ValueError(
                    f"{where}: policy.use_choice={old!r} with policy.head={kw['head']!r}; keep one: "
                    "head 'flow' or 'choice'"
                )
            kw["head"] = head
        known = {f.name for f in fields(cls)}
        unknown = sorted(str(k) for k in set(kw) - known)
        if unknown:
            raise ValueError(f"{where}: unknown policy field(s) {unknown[:8]}; known: {sorted(known)}")
        try:
            return cls(**kw)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None


# the PolicyConfig fields a command's flags of the same name set (`ervla eval` / `serve`, the studies, the
# benchmarks): the policy's noise `seed` is not one of them (EvalArgs.seed seeds the episodes)
FLAG_FIELDS = (
    "mode",
    "num_steps",
    "noise_scale",
    "noise_draw",
    "head",
    "snap_binary",
    "clip_actions",
    "compile",
)


def with_flags(saved: PolicyConfig, flags: object) -> PolicyConfig:
    """`saved` (a checkpoint's `read_saved_config`, or PolicyConfig() to check flags before any work) with
    each FLAG_FIELDS field that `flags` (a command's argument dataclass) has and sets: None keeps the saved
    value, so the saved snapping / clipping survive a --noise-scale. A bad value is PolicyConfig's own
    ValueError, after the flag it came from ("--noise-scale -1.0: policy.noise_scale=-1.0; use ...")."""
    cfg = saved
    for name in FLAG_FIELDS:
        value = getattr(flags, name, None)
        if value is None:
            continue
        try:
            cfg = replace(cfg, **{name: value})
        except ValueError as e:
            raise ValueError(f"--{name.replace('_', '-')} {value!r}: {e}") from None
    return cfg


def refresh_every(mode: Any, field: str = "policy.mode") -> int | None:
    """A mode's CoT refresh period: None for no_cot, 1 for cot, k for refresh=k (1 <= k < 10**6);
    ValueError naming `field` otherwise."""
    if mode == "no_cot":
        return None
    if mode == "cot":
        return 1
    m = _REFRESH.fullmatch(mode) if isinstance(mode, str) else None
    if m is not None and int(m.group(1)) >= 1:
        return int(m.group(1))
    shown = repr(mode) if len(repr(mode)) <= 40 else repr(mode)[:37] + "..."
    raise ValueError(f"{field}={shown}; use 'no_cot', 'cot' or 'refresh=k' with 1 <= k < 1000000")
