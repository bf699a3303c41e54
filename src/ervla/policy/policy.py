"""Inference: checkpoint + normalization stats + processor -> `infer(obs)` -> de-normalized action chunk.

A policy is a model between two pipelines of transforms (`ervla.policy.transforms`, as openpi composes
them): the state goes in through FiniteGuard and Normalize, the chunk comes out through Unnormalize,
FiniteGuard, SnapGripper, Clip and DeltaToAbsolute. `infer(obs)` is `infer_batch` of one observation: one
code path. Modes: `ervla.policy.config`; the folder: `ervla.policy.artifact`.

Every call encodes its prefix once; the DiT's Euler steps all reuse that one cache (`ERVLA.sample_actions`).
Embodiments: `ErvlaPolicy.load(folder, embodiment=NAME)` (or `policy.with_embodiment(NAME)`) acts with
that one's normalization and layout; without a name, the default (the mixture's first corpus).
Observations: {"images": {view: (H, W, 3) uint8}, "instruction": str, "state": (D_state,) raw}.

Robot-facing guards (on by default, so also in `ervla serve` and `ervla eval`):
  - the state is checked finite in float32 and in the model's dtype (1e39 overflows float32 to inf);
  - every chunk is checked finite in float32, the dtype it is returned in; NaN/Inf raises
    `NonFiniteActionError`, never returns actions;
  - chunks are clipped to `ActionLimits` stored in policy.json (default from the training stats, see
    `ActionLimits.from_stats`); `out["clipped"]` counts the clipped values per action dim;
  - loading checks the stats' widths against the model config and policy.json before reading weights.
Action convention: the model predicts the training targets (`ervla.data.samples.action_chunk`). Where the
training data was turned into deltas (`DeltaConfig`, saved in policy.json as "delta"), `infer` rebuilds
the dataset's absolute targets from the state of the observation (the chunk's start):
a[delta.action_dims] = delta + state[delta.state_dims], the wrap_dims (Euler angles) wrapped back to
[-pi, pi). Clipping to `ActionLimits` happens before, in the trained (delta) units the default limits are
computed in. Data stored as per-step deltas (LIBERO) has no DeltaConfig and is returned as stored.
Episode state (CoT cache, refresh counter, noise generator) lives in an `EpisodeState`; `infer` uses the
policy's own one unless given another, and `new_session()` gives each client of a server its own.
A given CoT: `infer(obs, cot=text)` acts on the /cot prompt holding `text` instead of one the model writes
(an operator's correction of the plan, a counterfactual probe of whether the actions follow the CoT); it is
checked by `check_cot` (a string of at most MAX_COT_CHARS characters and cfg.max_cot_tokens tokens, no
control characters, no structural token), becomes the episode's cached CoT (refresh=k reuses it until its
next regeneration), and needs a model trained with CoT; without a mode the call acts in "cot".
Real-time chunking: `infer(obs, rtc={"prefix": (P, D_action), "delay": d})` takes the previous chunk's
actions from this request's step on (raw units, as `infer` returned them) and the d of them that execute
while the model thinks; the flow head inpaints them (`ervla.model.ervla.rtc`, config `policy.rtc_config`), the
choice head picks the candidate most consistent with them. The prefix is clipped to the action limits.
"""

from __future__ import annotations

import logging
import time
import unicodedata
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ervla.data.embodiments import DEFAULT_EMBODIMENT, EmbodimentStats
from ervla.data.normalize import Normalizer, NormMode, PaddedNormalizer
from ervla.data.samples import DeltaConfig
from ervla.data.stats import DatasetStats
from ervla.integrity import write_manifest
from ervla.model.base import BACKBONE_DIR
from ervla.model.ervla.model import ERVLA
from ervla.model.ervla.rtc import RtcConfig, RtcGuide, prefix_weights
from ervla.model.registry import model_class
from ervla.model.vlm.processor import ErvlaProcessor
from ervla.policy.artifact import (
    ActionLimits,
    ObservationSpec,
    check_widths,
    embodiment_entry,
    norm_mode_of,
    read_policy_folder,
    write_policy_files,
)
from ervla.policy.config import MAX_COT_CHARS, MODES, PolicyConfig, refresh_every
from ervla.policy.transforms import (
    AbsoluteToDelta,
    AsFloat32,
    Clip,
    Compose,
    DeltaToAbsolute,
    FiniteGuard,
    Normalize,
    SnapGripper,
    Unnormalize,
)

logger = logging.getLogger(__name__)


class EpisodeState:
    """One episode's inference state: cached CoT, refresh counter, noise generator (one per session)."""

    def __init__(self, seed: int | None) -> None:
        self.seed = seed  # None = a fresh random seed at every reset
        self.reset()

    def reset(self) -> None:
        self.calls = 0  # infer calls since the reset
        self.cot: str | None = None  # the CoT reused between refreshes
        self.noise: torch.Tensor | None = None  # the episode's one flow noise (PolicyConfig.noise_draw)
        seed = self.seed if self.seed is not None else int(torch.randint(0, 2**62, (1,)))
        self.generator = torch.Generator().manual_seed(seed)

    def snapshot(self) -> tuple[int, str | None, torch.Tensor, torch.Tensor | None]:
        """What `restore` needs to undo calls made since: counter, cached CoT, generator state, the noise
        of a one-draw episode."""
        return self.calls, self.cot, self.generator.get_state(), self.noise

    def restore(self, snap: tuple[int, str | None, torch.Tensor, torch.Tensor | None]) -> None:
        self.calls, self.cot = snap[0], snap[1]
        self.generator.set_state(snap[2])
        self.noise = snap[3]


class PolicySession:
    """A per-client view of a shared `ErvlaPolicy`: same model, own `EpisodeState` (`infer`, `reset`)."""

    def __init__(self, policy: ErvlaPolicy) -> None:
        self.policy = policy
        self.episode = EpisodeState(policy.cfg.seed)

    @property
    def supported_modes(self) -> tuple[str, ...]:
        return self.policy.supported_modes

    def check_mode(self, mode: str) -> str:
        return self.policy.check_mode(mode)

    def infer(
        self,
        obs: Mapping[str, Any],
        mode: str | None = None,
        on_cot: Callable[[str], None] | None = None,
        rtc: Mapping[str, Any] | None = None,
        cot: str | None = None,
    ) -> dict[str, Any]:
        return self.policy.infer(obs, episode=self.episode, mode=mode, on_cot=on_cot, rtc=rtc, cot=cot)

    def check_rtc(self, rtc: Any) -> tuple[np.ndarray, int]:
        return self.policy.check_rtc(rtc)

    def check_cot(self, cot: Any) -> str:
        return self.policy.check_cot(cot)

    def reset(self, episode_seed: int | None = None) -> None:
        """A new episode for this client; episode_seed as `ErvlaPolicy.reset` takes it (its own flow noise
        per episode; None restarts the policy's seed)."""
        self.episode = EpisodeState(self.policy._noise_seed(episode_seed))


class ErvlaPolicy:
    """A loaded ERVLA + processor + normalizer; `infer(obs)` returns {"actions" (T, D_action), "cot"}."""

    def __init__(
        self,
        model: ERVLA,
        processor: ErvlaProcessor,
        stats: DatasetStats,
        norm_mode: NormMode | Mapping[str, NormMode] = "gaussian",
        cfg: PolicyConfig | None = None,
        state_key: str = "observation.state",
        action_key: str = "action",
        device: torch.device | str | None = None,
        action_limits: ActionLimits | None = None,
        observation: ObservationSpec | None = None,
        delta: DeltaConfig | None = None,
        embodiments: EmbodimentStats | None = None,
        embodiment: str | None = None,
        embodiment_meta: Mapping[str, Mapping[str, Any]] | None = None,
        source: str | None = None,
    ):
        """stats: the acting embodiment's. embodiments: every embodiment of the checkpoint (None = this
        one only), embodiment: the acting one's name (None = the observation spec's, else the set's
        default, else "default"); embodiment_meta: policy.json's per-embodiment entries (limits and
        observation spec of the others, used by `with_embodiment` and `save`); source: the folder it was
        loaded from (errors name it)."""
        self.source = source
        # sha256 over the folder's files (`ervla.integrity`): set by `load` and `save`, None in memory only
        self.fingerprint: str | None = None
        name = embodiment or (observation.embodiment if observation is not None else None)
        name = name or (embodiments.default if embodiments is not None else DEFAULT_EMBODIMENT)
        if embodiments is None:
            embodiments = EmbodimentStats.single(stats, name)
        elif name not in embodiments:
            raise ValueError(f"embodiment {name!r} is not one of the checkpoint's {embodiments.names}")
        self.embodiment = name  # the embodiment whose stats, limits and layout `infer` uses
        self.embodiments = embodiments  # every embodiment's stats (saved with the policy)
        self._embodiment_meta = dict(embodiment_meta or {})
        if observation is not None and observation.embodiment != name:
            observation = replace(observation, embodiment=name)
        self.model = model.eval()  # ERVLA in eval mode
        self.processor = processor  # prompt building; shares the backbone's special tokens
        self.stats = stats  # saved with the policy
        self.norm_mode = norm_mode  # per-key or global normalization mode (the training one)
        cfg = PolicyConfig() if cfg is None else cfg  # None = the defaults
        self.cfg = cfg  # inference mode, steps, seed
        self.empty_cots = 0  # CoTs generated empty (each acted /no_cot); warned about once, then counted
        self.state_key, self.action_key = state_key, action_key  # stats keys of state and action
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.model.to(self.device)
        norm = Normalizer(
            stats,
            {state_key: norm_mode_of(norm_mode, state_key), action_key: norm_mode_of(norm_mode, action_key)},
        )
        mcfg = model.cfg
        if cfg.refresh_every is not None and not mcfg.cot:
            # a model trained without CoT labels never learned to write one: its "CoT" would be noise that the
            # action head was never conditioned on
            raise ValueError(
                f"policy.mode={cfg.mode!r} needs a model trained with CoT, but this one has model.cot=false; "
                "use mode='no_cot' (ervla eval / serve --mode no_cot)"
            )
        if cfg.head == "choice" and getattr(model, "choice_head", None) is None:
            raise ValueError(no_choice_head_error(model, source or "the model"))
        if cfg.compile:
            if isinstance(model, ERVLA):
                model.compile_dit()
            else:
                logger.warning(
                    "policy.compile: %s has no DiT to compile; running eager", type(model).__name__
                )
        self._state_norm = PaddedNormalizer(norm, width=mcfg.backbone.state_dim, keys=(state_key,))
        self._action_norm = PaddedNormalizer(norm, width=mcfg.action_dim, keys=(action_key,))
        # the embodiment's real action dims: the DiT was trained with the padding masked out
        self._dim_mask = torch.arange(mcfg.action_dim, device=self.device) < norm.width(action_key)
        check_widths(stats, state_key, action_key, mcfg, "stats")
        # bounds of the robot's action space, applied when cfg.clip_actions
        self.action_limits = action_limits or ActionLimits.from_stats(stats[action_key])
        self._snap = SnapGripper.from_stats(stats[action_key])  # two-valued action dims (grippers)
        if self.action_limits.width != norm.width(action_key):
            raise ValueError(
                f"action_limits ({self.action_limits.source}) have {self.action_limits.width} dims but the "
                f"action stats have {norm.width(action_key)}; give one bound per action dim"
            )
        views = getattr(getattr(processor, "cfg", None), "views", None)
        # what the policy expects and returns (advertised by the server)
        self.observation = observation or ObservationSpec(
            state_dim=norm.width(state_key),
            action_dim=norm.width(action_key),
            action_names=stats[action_key].names,
            views=None if views is None else tuple(views),
            embodiment=name,
        )
        # the training targets' delta convention (data.sample.delta): `infer` adds the state back
        self.delta = delta or DeltaConfig()
        for name, dims, width in (
            ("action_dims", self.delta.action_dims, norm.width(action_key)),
            ("state_dims", self.delta.state_dims, norm.width(state_key)),
        ):
            if any(not 0 <= j < width for j in dims):
                raise ValueError(
                    f"delta.{name}={dims} has dims outside the {width} dims of the stats; use the delta "
                    "config the checkpoint was trained with (data.sample.delta)"
                )
        self._episode = EpisodeState(cfg.seed)
        self.rtc_config = RtcConfig()  # real-time chunking's guidance (`infer(rtc=...)`)

    def reset(self, episode_seed: int | None = None) -> None:
        """Start a new episode: forget the cached CoT and restart the refresh counter and the noise seed.
        episode_seed (the evaluator passes its episode seed) gives each episode its own flow noise, so
        episodes of one fixed layout are not all the same sample; None restarts cfg.seed itself."""
        self._episode = EpisodeState(self._noise_seed(episode_seed))

    def _noise_seed(self, episode_seed: int | None) -> int | None:
        if episode_seed is None or self.cfg.seed is None:
            return self.cfg.seed
        return (self.cfg.seed * 1_000_003 + int(episode_seed)) % 2**62

    @property
    def embodiment_names(self) -> list[str]:
        """The embodiments this checkpoint can act as (`with_embodiment`)."""
        return self.embodiments.names

    def with_embodiment(self, name: str, action_limits: ActionLimits | None = None) -> ErvlaPolicy:
        """The same model acting as embodiment `name`: its stats, action layout, limits, observation spec.
        action_limits replaces the stored bounds of that embodiment."""
        if name not in self.embodiments:
            raise ValueError(f"embodiment {name!r} is not in this checkpoint; it has {self.embodiment_names}")
        stats = self.embodiments[name]
        if name == self.embodiment:
            limits, obs = self.action_limits, self.observation
        else:
            entry = self._embodiment_meta.get(name, {})
            limits, obs = embodiment_entry(entry, stats, (self.state_key, self.action_key), name, "policy")
        other = ErvlaPolicy(
            self.model,
            self.processor,
            stats,
            self.norm_mode,
            self.cfg,
            state_key=self.state_key,
            action_key=self.action_key,
            device=self.device,
            action_limits=action_limits or limits,
            observation=obs,
            delta=self.delta,
            embodiments=self.embodiments,
            embodiment=name,
            embodiment_meta=self._embodiment_meta,
            source=self.source,
        )
        other.fingerprint = self.fingerprint  # the same folder's files
        other.rtc_config = self.rtc_config
        return other

    def new_session(self) -> PolicySession:
        """A client session sharing this model with its own episode state (what `ervla serve` uses)."""
        return PolicySession(self)

    @property
    def supported_modes(self) -> tuple[str, ...]:
        """The mode families `infer(mode=...)` takes: all of `MODES`, or only "no_cot" for a model trained
        without CoT (it never learned to write one)."""
        return MODES if self.model.cfg.cot else ("no_cot",)

    def _acting_mode(self, mode: str | None, cot: str | None) -> str:
        """The mode a call acts in: its own (checked) or cfg.mode; with a given CoT "cot" when none is named,
        and a ValueError naming 'cot' when the named mode writes none (no_cot)."""
        if cot is None:
            return self.cfg.mode if mode is None else self.check_mode(mode)
        acting = "cot" if mode is None else self.check_mode(mode)
        if refresh_every(acting) is None:
            raise ValueError(
                f"cot is given with mode={acting!r}, which acts without a CoT; send mode '/cot' (or "
                "refresh=k) with it, or drop 'cot'"
            )
        return acting

    def check_mode(self, mode: str) -> str:
        """`mode` if this checkpoint can act in it, else a ValueError naming the field 'mode' and the fix."""
        k = refresh_every(mode, "mode")
        if k is not None and not self.model.cfg.cot:
            raise ValueError(
                f"mode={mode!r} needs a model trained with CoT, but this checkpoint has model.cot=false; "
                f"it supports {list(self.supported_modes)}"
            )
        return mode

    def check_cot(self, cot: Any) -> str:
        """A CoT given to act on -> the text, else a ValueError naming 'cot' and the fix (never quoting the
        text): a non-empty string of at most MAX_COT_CHARS characters and cfg.max_cot_tokens tokens, without
        control characters (newline and tab pass) or structural tokens, for a model trained with CoT."""
        if not isinstance(cot, str):
            raise ValueError(f"cot must be a string (the CoT text to act on), got {type(cot).__name__}")
        if not self.model.cfg.cot:
            raise ValueError(
                "cot: this checkpoint was trained without CoT (model.cot=false), so it cannot act on one; "
                "drop 'cot'"
            )
        if not cot.strip():
            raise ValueError(
                "cot is empty; send the CoT text to act on, or drop 'cot' (the model writes one)"
            )
        if len(cot) > MAX_COT_CHARS:
            raise ValueError(f"cot has {len(cot)} characters; at most {MAX_COT_CHARS}")
        bad = [i for i, c in enumerate(cot) if c not in "\n\t" and unicodedata.category(c) in ("Cc", "Cs")]
        if bad:
            raise ValueError(f"cot holds {len(bad)} control character(s), first at {bad[0]}; send plain text")
        try:
            ids = self.processor.cot_ids(cot)
        except ValueError as e:
            raise ValueError(f"cot: {e}") from None
        if len(ids) > self.cfg.max_cot_tokens:
            raise ValueError(
                f"cot is {len(ids)} tokens; at most policy.max_cot_tokens={self.cfg.max_cot_tokens}"
            )
        return cot

    def check_rtc(self, rtc: Any) -> tuple[np.ndarray, int]:
        """A real-time-chunking request {"prefix": (P, D_action) numbers, "delay": d} -> (prefix float32,
        d), with 1 <= P <= the horizon and 0 <= d <= P; else a ValueError naming 'rtc.prefix' / 'rtc.delay'
        and the fix (never quoting the values)."""
        if not isinstance(self.model, ERVLA):
            raise ValueError("rtc: this checkpoint's model has no flow or choice head to guide; drop 'rtc'")
        if not isinstance(rtc, Mapping) or set(rtc) != {"prefix", "delay"}:
            keys = sorted(str(k)[:16] for k in rtc)[:4] if isinstance(rtc, Mapping) else type(rtc).__name__
            raise ValueError(f"rtc must be a map with exactly 'prefix' and 'delay', got {keys}")
        T, D = self.model.cfg.horizon, self.observation.action_dim
        try:
            prefix = np.asarray(rtc["prefix"])
        except (TypeError, ValueError):
            raise ValueError("rtc.prefix must be a (P, D_action) array of numbers") from None
        if prefix.dtype.kind not in "fiu" or prefix.ndim != 2 or prefix.shape[1] != D:
            raise ValueError(
                f"rtc.prefix has dtype {prefix.dtype.str} shape {prefix.shape[:4]}; expected (P, {D}) "
                "numbers (the previous chunk's actions from this request's step on)"
            )
        if not 1 <= prefix.shape[0] <= T:
            raise ValueError(f"rtc.prefix has {prefix.shape[0]} actions; give 1..{T} (the chunk horizon)")
        with np.errstate(over="ignore", invalid="ignore"):
            prefix = prefix.astype(np.float32)
        if not np.isfinite(prefix).all():
            raise ValueError("rtc.prefix has NaN/Inf values (in float32); send the previous chunk's actions")
        delay = rtc["delay"]
        if isinstance(delay, bool) or not isinstance(delay, int | np.integer):
            raise ValueError(
                f"rtc.delay must be an integer number of control steps, got {type(delay).__name__}"
            )
        if not 0 <= int(delay) <= prefix.shape[0]:
            raise ValueError(
                f"rtc.delay={int(delay)}; use 0..{prefix.shape[0]} (at most the prefix's actions)"
            )
        return prefix, int(delay)

    def _rtc_guide(self, rtc: list[Mapping[str, Any] | None], states: list[Any]) -> RtcGuide | None:
        """The requests of a batch in model units (None when no row has one): each prefix clipped to the
        action limits, put in the trained convention (deltas against its observation's state), normalized,
        padded to (T, width); a row without a request has zero weights, so it samples unguided."""
        if all(r is None for r in rtc):
            return None
        T, width = self.model.cfg.horizon, self.model.cfg.action_dim
        target, weights = torch.zeros(len(rtc), T, width), torch.zeros(len(rtc), T, width)
        dims = self._dim_mask.cpu().float().view(1, width)
        for i, (request, state) in enumerate(zip(rtc, states, strict=True)):
            if request is None:
                continue
            prefix, delay = self.check_rtc(request)
            trained = AbsoluteToDelta(self.delta)({"actions": prefix, "state": state})["actions"]
            trained = self.action_limits.clip(trained)[0]
            enc = self._action_norm.encode({self.action_key: trained})[self.action_key]
            target[i, : len(prefix)] = torch.as_tensor(np.asarray(enc, np.float32))
            w = prefix_weights(T, delay, len(prefix), self.rtc_config.schedule)
            weights[i] = w.view(T, 1) * dims
        return RtcGuide(target.to(self.device), weights.to(self.device), self.rtc_config)

    # ------------------------------------------------------------------------------------------------

    def infer(
        self,
        obs: Mapping[str, Any],
        episode: EpisodeState | None = None,
        mode: str | None = None,
        on_cot: Callable[[str], None] | None = None,
        rtc: Mapping[str, Any] | None = None,
        cot: str | None = None,
    ) -> dict[str, Any]:
        """obs {"images", "instruction", "state"} -> {"actions": (T, D_action) float32 raw units,
        "cot": CoT text used (None for /no_cot), "mode": the mode acted in, "timing": seconds per stage,
        "clipped": (D_action,) int64 values clipped per dim (all 0 when clipping is off)}.

        episode: whose CoT cache / counter / generator to use (default: this policy's own).
        mode: this call's mode (default cfg.mode); it reads and updates only `episode`, never the policy,
        so clients of one server can each ask their own. The refresh counter counts every call of the
        episode whatever its mode: refresh=k regenerates when the episode's call count is a multiple of k.
        on_cot: called with the CoT text as soon as it is generated (not when reused), before the actions.
        rtc: {"prefix": (P, D_action), "delay": d}, real-time chunking (module docstring; `check_rtc`).
        cot: a CoT text to act on instead of generating one (module docstring; `check_cot`); on_cot is not
        called for it.
        Raises ValueError naming 'state' for a state that is not finite in the model's dtypes, and
        NonFiniteActionError when the model's chunk is not finite; the episode is then as it was before the
        call (this is `infer_batch` of one observation, all or nothing as it is).
        """
        ep = self._episode if episode is None else episode
        return self._act([obs], [ep], [mode], [on_cot], [rtc], [cot])[0]  # infer_batch of one

    def _noise(self, ep: EpisodeState) -> torch.Tensor:
        """The flow's initial noise (1, T, action_dim) from the episode's generator, times noise_scale
        (drawn even at scale 0, so a scale never shifts the generator's stream for later calls). With
        noise_draw "episode" the first call's draw is kept and every later call of the episode reuses it."""
        if self.cfg.noise_draw == "episode" and ep.noise is not None:
            return ep.noise * self.cfg.noise_scale
        shape = (1, self.model.cfg.horizon, self.model.cfg.action_dim)
        draw = torch.randn(*shape, generator=ep.generator)
        if self.cfg.noise_draw == "episode":
            ep.noise = draw
        return draw * self.cfg.noise_scale

    def input_transforms(self) -> Compose:
        """raw state (S,) -> normalized, padded (60,), checked finite in every dtype it passes."""
        dtype = next(self.model.backbone.parameters()).dtype
        return Compose(
            [
                AsFloat32("state"),
                FiniteGuard("state", "float32 (the dtype the model consumes)"),
                Normalize(self._state_norm, self.state_key, "state"),
                FiniteGuard("state", "float32 after normalization with the training stats"),
                FiniteGuard("state", f"{dtype} (the model's dtype)", cast=dtype),
            ]
        )

    def output_transforms(self) -> Compose:
        """normalized padded chunk (T, 60) + raw state (S,) -> (T, D) float32 in the dataset's convention,
        checked finite, snapped and clipped (in the trained units) as `cfg` says; "clipped" counts (D,).
        Built from the current cfg, limits and delta, so a changed `policy.cfg` applies at the next call."""
        steps = [
            Unnormalize(self._action_norm, self.action_key, "actions"),
            FiniteGuard("actions", "float32", model_output=True),  # the dtype the chunk is returned in
        ]
        if self.cfg.snap_binary:
            steps.append(self._snap)
        if self.cfg.clip_actions:
            steps.append(Clip(self.action_limits))
        steps.append(DeltaToAbsolute(self.delta))
        return Compose(steps)

    def _guard_chunk(self, chunk: np.ndarray, state: Any) -> tuple[np.ndarray, np.ndarray]:
        """`output_transforms` of one chunk: (actions (T, D) float32, clip counts (D,) int64; all 0 when
        clipping is off)."""
        out = self.output_transforms()({"actions": chunk, "state": state})
        clipped = out.get("clipped")
        if clipped is None:
            clipped = np.zeros(out["actions"].shape[1], dtype=np.int64)
        return out["actions"], clipped

    def to_dataset_convention(self, actions: np.ndarray, state: Any) -> np.ndarray:
        """Trained targets (T, D) -> the dataset's actions (`DeltaToAbsolute` of this policy's delta)."""
        return DeltaToAbsolute(self.delta)({"actions": actions, "state": state})["actions"]

    def _state_tensor(self, state: Any) -> torch.Tensor:
        """raw state (S,) -> normalized, padded (1, 60) float32 on the device (`input_transforms`)."""
        enc = self.input_transforms()({"state": state})["state"]
        return torch.as_tensor(enc, dtype=torch.float32, device=self.device)[None]

    # batched inference over independent episodes (closed-loop evaluation with N envs, `ervla.eval`)

    @property
    def views(self) -> tuple[str, ...] | None:
        """The camera views the processor consumes (None: whichever views each observation has)."""
        v = self.processor.cfg.views
        return tuple(v) if v is not None else None

    def episode_state(self, episode_seed: int | None = None) -> EpisodeState:
        """A fresh episode for `infer_batch`: what `reset(episode_seed)` gives `infer` (CoT cache, counter,
        noise)."""
        return EpisodeState(self._noise_seed(episode_seed))

    def infer_batch(
        self,
        observations: list[Mapping[str, Any]],
        episodes: list[EpisodeState],
        modes: list[str | None] | None = None,
        on_cot: list[Callable[[str], None] | None] | None = None,
        rtc: list[Mapping[str, Any] | None] | None = None,
        cots: list[str | None] | None = None,
    ) -> list[dict[str, Any]]:
        """`infer` for B observations of B independent episodes in one backbone + DiT pass.

        episodes[i] (from `episode_state()`, or a `PolicySession`'s episode) is observation i's episode,
        updated in place. modes[i]: observation i's mode (None, or modes=None: cfg.mode), checked as `infer`
        checks it; a batch may mix them. on_cot[i]: called with observation i's CoT as soon as it is
        generated. rtc[i]: observation i's real-time-chunking request (None: unguided; see `infer`).
        cots[i]: a CoT to act on for observation i (None: as its mode says; see `infer`).
        Each draws its noise from its own generator, so result i is what `infer(obs_i,
        episode=episodes[i], mode=modes[i])` gives (up to float rounding of the padded batch), "mode"
        included; timing "cot" is its own generation, "act" the pass's time divided by B.
        All or nothing: when the call raises, no episode has advanced (counter, cached CoT, noise), so the
        caller can answer the observations one at a time as if this call never ran.
        """
        return self._act(observations, episodes, modes, on_cot, rtc, cots)

    def _act(
        self,
        observations: list[Mapping[str, Any]],
        episodes: list[EpisodeState],
        modes: list[str | None] | None,
        on_cot: list[Callable[[str], None] | None] | None,
        rtc: list[Mapping[str, Any] | None] | None,
        cots: list[str | None] | None = None,
    ) -> list[dict[str, Any]]:
        """What `infer` and `infer_batch` both run (one path; `infer` is the batch of one)."""
        n = len(observations)
        modes = [None] * n if modes is None else list(modes)
        on_cot = [None] * n if on_cot is None else list(on_cot)
        rtc = [None] * n if rtc is None else list(rtc)
        cots = [None] * n if cots is None else list(cots)
        if not observations or not n == len(episodes) == len(modes) == len(on_cot) == len(rtc) == len(cots):
            raise ValueError(
                f"infer_batch got {n} observations and {len(episodes)} episodes, {len(modes)} modes, "
                f"{len(on_cot)} on_cot callbacks, {len(cots)} cots, {len(rtc)} rtc requests; give one each"
            )
        given = [None if c is None else self.check_cot(c) for c in cots]  # refused before any work
        acting = [self._acting_mode(m, c) for m, c in zip(modes, given, strict=True)]
        state_t = torch.cat([self._state_tensor(o["state"]) for o in observations])  # refused before any work
        guide = self._rtc_guide(rtc, [o["state"] for o in observations])  # checked before any work too
        saved = {id(ep): (ep, ep.snapshot()) for ep in episodes}  # an episode may appear twice
        try:
            return self._pass(observations, episodes, acting, on_cot, state_t, guide, given)
        except BaseException:
            for ep, snap in saved.values():
                ep.restore(snap)
            raise

    def _pass(
        self,
        observations: list[Mapping[str, Any]],
        episodes: list[EpisodeState],
        modes: list[str],
        on_cot: list[Callable[[str], None] | None],
        state_t: torch.Tensor,
        guide: RtcGuide | None,
        given: list[str | None],
    ) -> list[dict[str, Any]]:
        samples, timings = [], []
        for obs, ep, mode, cb, cot in zip(observations, episodes, modes, on_cot, given, strict=True):
            sample = {"images": obs["images"], "instruction": obs["instruction"]}
            k, timing = refresh_every(mode), {}
            if cot is not None:  # the caller's CoT replaces the one the model would write now
                ep.cot = cot
            elif k is not None and (ep.cot is None or ep.calls % k == 0):
                t0 = time.perf_counter()
                ep.cot = self.generate_cot(sample)  # one observation at a time: greedy decoding's own loop
                timing["cot"] = time.perf_counter() - t0
                if cb is not None:
                    cb(ep.cot)
            ep.calls += 1
            if k is not None and ep.cot:
                sample["cot_text"] = ep.cot
            samples.append(sample)
            timings.append(timing)
        t1 = time.perf_counter()
        noise = torch.cat([self._noise(ep) for ep in episodes])
        # one pass mixes the modes: the processor builds each sample's own /cot (holding its CoT) or /no_cot
        # prompt and right-pads them, and the attention mask keeps every row to its own tokens
        batch = self._to_device(self.processor(samples, train=False))
        out = self.model.predict(
            batch,
            state_t,
            dim_mask=self._dim_mask,
            noise=noise,
            num_steps=self.cfg.num_steps,
            **({} if guide is None else {"rtc": guide}),
        )
        chunk = self._head_chunk(out).float().cpu().numpy()
        guarded = [self._guard_chunk(chunk[i], o["state"]) for i, o in enumerate(observations)]
        act = (time.perf_counter() - t1) / len(samples)
        results = [
            {
                "actions": actions,
                "cot": s.get("cot_text"),
                "mode": mode,
                "timing": {**timing, "act": act},
                "clipped": clipped,
            }
            for (actions, clipped), s, mode, timing in zip(guarded, samples, modes, timings, strict=True)
        ]
        if "goal" in out:  # a model trained with the grasp goal: where it expects the next grasp (diagnostic)
            goal = out["goal"].float().cpu().numpy()
            for i, (r, o) in enumerate(zip(results, observations, strict=True)):
                grasp = self.grasp_state(goal[i], o["state"])
                if np.isfinite(grasp).all():  # a reply carries only finite numbers (it may reach a robot)
                    r["grasp_state"] = grasp
        return results

    def grasp_state(self, goal: np.ndarray, state: Any) -> np.ndarray:
        """The goal head's normalized, padded state change (D,) + the raw state (S,) -> the raw state (S,)
        float32 the model expects at the episode's next gripper close (`ervla.data.goal`'s target)."""
        norm = self._state_norm.normalizer
        raw = np.asarray(state, dtype=np.float64)
        now = norm.normalize(self.state_key, raw)
        change = np.asarray(goal, np.float64)[: raw.shape[-1]]
        return norm.unnormalize(self.state_key, now + change).astype(np.float32)

    def generate_cot(self, sample: Mapping[str, Any]) -> str:
        """Greedy CoT text for one observation (images + instruction)."""
        prompt = self._to_device(self.processor.generation_prompt([dict(sample)]))
        new = self.model.backbone.generate_cot(
            prompt, max_new_tokens=self.cfg.max_cot_tokens, min_new_tokens=self.cfg.min_cot_tokens
        )
        text = self.processor.decode_cot(new[0])
        if not text:
            # warned once: a model that cannot write a CoT for an unseen instruction does so at every query
            self.empty_cots += 1
            if self.empty_cots == 1:
                logger.warning(
                    "the model generated an empty CoT; acting with /no_cot for this observation (further "
                    "empty CoTs are counted in policy.empty_cots, not logged)"
                )
        return text

    def _to_device(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        dtype = next(self.model.backbone.parameters()).dtype
        return {
            k: v.to(self.device, dtype=dtype) if v.is_floating_point() else v.to(self.device)
            for k, v in batch.items()
        }

    # ------------------------------------------------------------------------------------------------
    # one folder: model + processor + stats + policy.json

    def save(self, path: str | Path) -> None:
        path = Path(path)
        self.model.save_pretrained(path)
        self.processor.save_pretrained(path / BACKBONE_DIR)
        keys = (self.state_key, self.action_key)
        per = {
            n: embodiment_entry(self._embodiment_meta.get(n, {}), self.embodiments[n], keys, n, "policy")
            for n in self.embodiments
            if n != self.embodiment
        }
        per[self.embodiment] = (self.action_limits, self.observation)
        write_policy_files(
            path,
            self.embodiments,
            self.norm_mode,
            self.cfg,
            self.state_key,
            self.action_key,
            delta=self.delta,
            per_embodiment=per,
        )
        self.fingerprint = write_manifest(path)  # last: it covers every file written above

    def _head_chunk(self, out: Mapping[str, Any]) -> torch.Tensor:
        """The chunk of the head `cfg.head` names (B, T, D); a missing choice branch is an error, never a
        silent fall back to the flow chunk."""
        if self.cfg.head == "flow":
            return out["actions"]
        if "choice_actions" not in out:
            raise ValueError(no_choice_head_error(self.model, self.source or "the model"))
        return out["choice_actions"]

    @classmethod
    def load(
        cls,
        path: str | Path,
        cfg: PolicyConfig | None = None,
        device: torch.device | str = "cpu",
        torch_dtype: str | None = None,
        action_limits: str | Path | None = None,
        embodiment: str | None = None,
        verify: bool = True,
    ) -> ErvlaPolicy:
        """Config, weights, processor and normalization stats from one folder written by `save`.

        verify: check every file against the folder's manifest first (`ervla.integrity`): a missing,
        added, truncated or altered file is a `CheckpointError` naming it; a folder saved before manifests
        existed loads with a warning that it is unverified. False skips the check (the fingerprint is
        then computed over the files as they are). Either way `policy.fingerprint` is the folder's.

        embodiment: which of the checkpoint's embodiments to act as (None = its default); a folder of one
        unnamed embodiment (written before embodiments.json) takes the name given here.

        cfg: the PolicyConfig to act with (default: the saved one). To change some of the saved fields,
        `cfg=replace(read_saved_config(path), mode="cot")` (`with_flags` for a command's flags): a fresh
        PolicyConfig would replace the checkpoint's snapping / clipping with its defaults.
        action_limits: a user limits file ({"low": [...], "high": [...]}) replacing the stored bounds.
        Stats, limits and the observation spec are validated against the model config before the weights
        are read, so a mismatched stats.json fails fast naming the key and both widths.
        """
        if cfg is not None and not isinstance(cfg, PolicyConfig):
            raise TypeError(
                f"ErvlaPolicy.load(cfg={type(cfg).__name__}); pass a PolicyConfig, e.g. "
                "replace(read_saved_config(path), mode='cot') to change fields of the saved one"
            )
        folder = read_policy_folder(path, embodiment, action_limits, verify)  # no weights read yet
        cfg = cfg if cfg is not None else folder.saved_config
        model_cfg = folder.model_cfg
        # ERVLA or the AR CoT+FAST baseline, whichever the checkpoint's config names
        model = model_class(model_cfg).from_pretrained(folder.path, torch_dtype=torch_dtype)
        # T is the model config's; the processor's saved copy is checked against it, never trusted alone
        processor = ErvlaProcessor.from_pretrained(
            folder.path / BACKBONE_DIR, action_horizon=model_cfg.horizon
        )
        state_key, action_key = folder.keys
        policy = cls(
            model,
            processor,
            folder.stats,
            folder.meta["norm_mode"],
            cfg,
            state_key=state_key,
            action_key=action_key,
            device=device,
            action_limits=folder.limits,
            observation=folder.observation,
            delta=folder.delta,
            embodiments=folder.embodiments,
            embodiment=folder.embodiment,
            embodiment_meta=folder.per_meta,
            source=str(folder.path),
        )
        policy.fingerprint = folder.fingerprint
        return policy


def no_choice_head_error(model: Any, where: str) -> str:
    """The message for head="choice" (`--head choice`) on a model without a choice head, naming `where`."""
    # the AR baseline has no choice branch at all; an ERVLA trained without one holds None
    ar = not hasattr(model, "choice_head")
    why = "the AR CoT+FAST baseline" if ar else "trained with model.choice=false"
    return (
        f"{where} has no choice head ({why}), so PolicyConfig.head='choice' (--head choice) has no chunk "
        "to return; use the flow head (head='flow', --head flow)"
    )
