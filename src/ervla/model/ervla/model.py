"""The ERVLA model: VLM backbone + choice branch + DiT flow-matching expert on the (truncated) KV cache.

    L = l_vlm L_vlm + l_flow L_flow + l_choice L_choice + l_score L_score       (paper Sec. 2.3)
    (+ l_goal L_goal where the optional grasp-goal head is on: `ervla.model.ervla.goal_head`, not the paper's)

One backbone pass per step gives the CoT cross-entropy, the control-query hidden states (choice branch) and
the per-layer cache. The DiT then reads the cache of the semantic prefix [0, m_cond) of every sample:
images, instruction and the CoT when there is one, as the paper's App. C defines it (knowledge truncation;
with it off, every real position, the control-query turn included) -- detached first under knowledge
insulation, otherwise the flow loss trains the VLM end to end (the paper's default). Time
convention and the sampler: `ervla.model.ervla.flow`.

Action tensors are normalized and padded to `cfg.action_dim` (`ervla.data.normalize`); `action_mask`
(B, T, D) bool marks the real dims and steps (`flow.action_mask`), so padding never enters a loss.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from ervla.integrity import check_safetensors, check_state_dict
from ervla.io_utils import honour_umask
from ervla.model.base import BACKBONE_DIR, CONFIG_FILE, ActionModel, register_model
from ervla.model.config import ERVLAConfig
from ervla.model.ervla.choice import ChoiceHead, candidate_errors, choice_loss, score_loss, select
from ervla.model.ervla.dit import ActionDiT, DiTContext, vlm_key_mask
from ervla.model.ervla.flow import euler_sample, flow_loss, interpolate, sample_time, velocity_target
from ervla.model.ervla.goal_head import GoalHead, goal_loss
from ervla.model.ervla.readout import GridReadout, config_image_token_id, image_grids
from ervla.model.ervla.rtc import RtcGuide, prefix_distance, rtc_euler_sample
from ervla.model.vlm.backbone import BackboneOutput, VLMBackbone
from ervla.model.vlm.packing import gather_sample_kv, image_runs

logger = logging.getLogger(__name__)

HEADS_FILE = "ervla_heads.safetensors"  # DiT + choice head (the backbone saves its own parameters)
LOSS_KEYS = ("loss", "vlm", "flow", "choice", "score")  # keys of the dict `forward` returns
GOAL_KEY = "goal"  # one more key `forward` returns where the grasp-goal head is on (loss_weights.goal > 0)
PER_SAMPLE_KEYS = ("vlm/sample", "flow/sample", "choice/sample", "score/sample")  # forward(per_sample=True)


@register_model("ervla")
class ERVLA(ActionModel):
    """forward(batch, state, actions, action_mask) -> loss dict; sample_actions(batch, state) -> chunk."""

    def __init__(self, cfg: ERVLAConfig, backbone: VLMBackbone):
        super().__init__()
        for name in ("action_horizon", "state_dim"):
            if getattr(backbone.cfg, name) != getattr(cfg.backbone, name):
                raise ValueError(
                    f"backbone.{name}={getattr(backbone.cfg, name)} but the ERVLAConfig has "
                    f"backbone.{name}={getattr(cfg.backbone, name)}; build the backbone from cfg.backbone"
                )
        self.cfg = cfg  # the resolved configuration (saved with every checkpoint)
        self.backbone = backbone  # VLM with control tokens
        self.dit = ActionDiT(
            cfg.dit,
            action_dim=cfg.action_dim,
            state_dim=cfg.backbone.state_dim,
            horizon=cfg.horizon,
            vlm_num_layers=backbone.num_layers,
            vlm_num_kv_heads=backbone.num_kv_heads,
            vlm_head_dim=backbone.head_dim,
        )
        # the "No Choice" ablation has no choice parameters at all (nothing unused in a DDP graph)
        self.choice_head = (
            ChoiceHead(cfg.choice_head, backbone.hidden_size, cfg.action_dim) if cfg.choice else None
        )
        # optional position-keeping image readout (not in the paper); its two projections start at zero, so
        # a fresh readout leaves the heads exactly as without it
        self.readout = None
        if cfg.readout.kind == "grid":
            self.readout = GridReadout(cfg.readout, backbone.hidden_size, len(cfg.processor.views))
            self.readout_dit = nn.Linear(cfg.readout.hidden, cfg.dit.hidden_size)
            heads = [self.readout_dit]
            if cfg.choice:
                self.readout_choice = nn.Linear(cfg.readout.hidden, backbone.hidden_size)
                heads.append(self.readout_choice)
            for lin in heads:
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)
        # optional grasp-goal regression (not in the paper): on the readout's features, else the score state
        self.goal_head = None
        if cfg.loss_weights.goal > 0:
            width = cfg.readout.hidden if self.readout is not None else backbone.hidden_size
            self.goal_head = GoalHead(cfg.goal_head, width, cfg.action_dim)
        # `compile_dit`'s torch.compile'd DiT forward (None = eager); a plain function, not a submodule, so
        # the state dict and checkpoints are the same either way
        self._dit_compiled: Callable[..., Tensor] | None = None
        on = {True: "on", False: "off"}
        logger.info(
            "ERVLA: action DiT of %d blocks reading VLM layers %s (kv projection %s); choice head %s; "
            "knowledge truncation (the DiT reads the semantic prefix, images + instruction + CoT, not the "
            "control-query turn after it) %s; "
            "knowledge insulation (the flow loss does not train the VLM) %s",
            cfg.dit.num_layers, self.dit.layer_map, on[bool(self.dit.project_kv)], on[bool(cfg.choice)],
            on[bool(cfg.knowledge_truncation)], on[bool(cfg.knowledge_insulation)],
        )  # fmt: skip

    def freeze_untrained_vlm(self, vlm_data: bool) -> bool:
        """Freeze the VLM's weights when no loss can reach them: no choice branch, knowledge insulation, no
        CoT and no action-free VLM data (`vlm_data`, e.g. a VQA corpus in the mixture). Otherwise AdamW's
        decoupled weight decay still shrinks every VLM matrix by lr x wd per step through the zero-gradient
        LM term that keeps DDP graphs alike (measured: docs/results/knowledge.md). Returns True if frozen."""
        cfg = self.cfg
        if cfg.choice or not cfg.knowledge_insulation or cfg.cot or vlm_data:
            return False
        self.backbone.vlm.requires_grad_(False)
        logger.info("the VLM receives no gradient (no choice, insulation, no CoT, no VQA data): frozen")
        return True

    @classmethod
    def from_config(cls, cfg: ERVLAConfig) -> ERVLA:
        """Load the backbone named by cfg.backbone (hub id or folder) and build fresh heads."""
        return cls(cfg, VLMBackbone.from_pretrained(cfg.backbone))

    # ------------------------------------------------------------------------------------------------

    def dit_context(self, out: BackboneOutput, attention_mask: Tensor) -> DiTContext:
        """Backbone output + attention_mask (B, S) -> the DiT's view of the cache (truncation, insulation)."""
        keys, values = out.keys, out.values
        if self.cfg.knowledge_insulation:
            keys = tuple(k.detach() for k in keys)
            values = tuple(v.detach() for v in values)
        if out.sample_row is not None:
            # packed: each sample's own span of its row -> (N, kv_heads, P, d) + key mask (N, P); with
            # truncation its semantic prefix, without it all its real tokens (control turn included)
            span = out.prefix_len if self.cfg.knowledge_truncation else out.sample_len
            keys, values, mask = gather_sample_kv(keys, values, out.sample_row, out.sample_start, span)
            return self.dit.prepare_context(keys, values, mask)
        mask = vlm_key_mask(attention_mask, out.prefix_len, truncate=self.cfg.knowledge_truncation)
        return self.dit.prepare_context(keys, values, mask)

    def image_readout(
        self, out: BackboneOutput, batch: dict[str, Tensor], detach: bool = False
    ) -> Tensor | None:
        """(B, readout.hidden) position-keeping image features from the last-layer image-token states
        (detached from the VLM when `detach`), or None without a readout (`ervla.model.ervla.readout`)."""
        if self.readout is None:
            return None
        ids = batch["input_ids"]
        image = ids == config_image_token_id(self.backbone.vlm.config)
        if out.segment_ids is not None:  # packed rows: the packed sample of every position
            owner, n = out.segment_ids, int(out.sample_row.shape[0])
        else:
            owner = torch.arange(ids.shape[0], device=ids.device).view(-1, 1).expand_as(ids)
            n = ids.shape[0]
        vision = getattr(self.backbone.vlm.config, "vision_config", None)
        merge = int(getattr(vision, "spatial_merge_size", 1) or 1)
        counts = self._image_token_counts(image, batch)
        hidden = out.hidden.detach() if detach else out.hidden
        return self.readout(hidden, image, owner, image_grids(batch, counts, merge), n)

    def _image_token_counts(self, image: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """Tokens per image for the families without `image_grid_thw` (square images), from the runs of
        image tokens in row-major order: a run is one image, or, where a family writes its views' tokens
        back to back (PaliGemma), the configured number of equal square images."""
        if batch.get("image_grid_thw") is not None:
            return batch["image_grid_thw"].new_zeros(0)
        runs = [e - s for row in image for s, e in image_runs(row.long())]
        views = len(self.cfg.processor.views)
        counts: list[int] = []
        for n in runs:
            square = round(n**0.5) ** 2 == n
            split = n % views == 0 and round((n // views) ** 0.5) ** 2 == n // views
            counts += [n] if square or not split else [n // views] * views
        return torch.tensor(counts, dtype=torch.long)

    def forward(
        self,
        batch: dict[str, Tensor],
        state: Tensor,
        actions: Tensor,
        action_mask: Tensor | None = None,
        *,
        noise: Tensor | None = None,
        t: Tensor | None = None,
        generator: torch.Generator | None = None,
        per_sample: bool = False,
        goal: Tensor | None = None,
        goal_mask: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Training losses.

        batch: ErvlaProcessor output; state (B, state_dim) and actions (B, T, action_dim) normalized and
        padded; action_mask (B, T, action_dim) bool (None = all real); noise (B, T, action_dim) and flow
        time t (B,) default to fresh draws (from `generator`, on CPU, then moved). Returns scalar tensors
        {"loss", "vlm", "flow", "choice", "score"} (the unweighted terms and the weighted total).
        A packed batch (`ervla.model.vlm.packing.pack_batch`) holds B = N samples: per-sample tensors in its
        packed sample order (pass them to pack_batch as `extras`). per_sample=True adds the terms per
        sample, "vlm/sample", "flow/sample", "choice/sample", "score/sample" (B,) (diagnostics).
        goal (B, action_dim) and goal_mask (B, action_dim) bool: `ervla.data.goal`'s targets, required where
        the goal head is on (loss_weights.goal > 0), which adds "goal" (its masked MSE) to the dict.
        """
        cfg, lw = self.cfg, self.cfg.loss_weights
        B, T, D = actions.shape
        if (cfg.horizon, cfg.action_dim) != (T, D):
            raise ValueError(
                f"actions have shape {tuple(actions.shape)}; expected (B, horizon={cfg.horizon}, "
                f"action_dim={cfg.action_dim}); pad with ervla.data.normalize.pad_to_width"
            )
        out = self.backbone(batch, state, compute_lm_loss=lw.vlm > 0)
        zero = out.hidden.new_zeros((), dtype=torch.float32)
        losses = {"vlm": out.lm_loss.float() if out.lm_loss is not None else zero}

        # flow matching on the DiT (time convention: ervla.model.ervla.flow)
        if noise is None:
            noise = torch.randn(B, T, D, generator=generator).to(actions.device)
        if t is None:
            t = sample_time(B, cfg.flow, generator).to(actions.device)
        actions_f = actions.float()
        x_t = interpolate(actions_f, noise.float(), t)
        dim_mask = None if action_mask is None else action_mask.any(dim=1)  # (B, D) real action dims
        # under knowledge insulation the DiT's readout reads detached VLM states, the choice branch's does not
        seen = self.image_readout(out, batch)
        seen_dit = self.image_readout(out, batch, detach=True) if cfg.knowledge_insulation else seen
        v = self.dit(x_t, t, state, self.dit_context(out, batch["attention_mask"]), dim_mask,
                     cond=self._dit_cond(seen_dit))  # fmt: skip
        u = velocity_target(actions_f, noise.float())
        losses["flow"] = flow_loss(v, u, action_mask)
        if per_sample:
            sq = (v.float() - u).pow(2)
            m = torch.ones_like(sq) if action_mask is None else action_mask.to(sq.dtype)
            losses["flow/sample"] = (sq * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1.0)
            labels = batch.get("labels")
            losses["vlm/sample"] = (
                self.backbone.lm_loss_per_sample(out, labels) if labels is not None else zero.expand(B)
            )

        # choice branch on the control-query hidden states
        if self.choice_head is not None:
            cands, scores = self.choice_head(*self._choice_inputs(out, seen))
            errors = candidate_errors(cands, actions_f, action_mask)
            losses["choice"] = choice_loss(errors, action_mask)
            losses["score"] = score_loss(scores, errors, action_mask)
            if per_sample:
                losses["choice/sample"] = errors.min(dim=1).values
                losses["score/sample"] = (scores.float() - errors.detach().float()).pow(2).sum(dim=1)
        else:
            losses["choice"] = losses["score"] = zero
            if per_sample:
                losses["choice/sample"] = losses["score/sample"] = zero.expand(B)
        losses["loss"] = (
            lw.vlm * losses["vlm"]
            + lw.flow * losses["flow"]
            + lw.choice * losses["choice"]
            + lw.score * losses["score"]
        )
        keys = LOSS_KEYS + (PER_SAMPLE_KEYS if per_sample else ())
        if self.goal_head is not None:
            losses[GOAL_KEY] = self._goal_loss(out, seen, goal, goal_mask)
            losses["loss"] = losses["loss"] + lw.goal * losses[GOAL_KEY]
            keys += (GOAL_KEY,)
        return {k: losses[k] for k in keys}

    def _goal_loss(
        self, out: BackboneOutput, seen: Tensor | None, goal: Tensor | None, goal_mask: Tensor | None
    ) -> Tensor:
        """The goal head's masked MSE on the readout's features (else the score state) of this pass."""
        if goal is None or goal_mask is None:
            raise ValueError(
                f"model.loss_weights.goal={self.cfg.loss_weights.goal} but the batch has no goal targets; "
                "set data.sample.goal.gripper_dim (the gripper command's action dim) or loss_weights.goal=0"
            )
        features = seen if seen is not None else out.score_hidden
        return goal_loss(self.goal_head(features), goal, goal_mask)

    @torch.no_grad()
    def sample_actions(
        self,
        batch: dict[str, Tensor],
        state: Tensor,
        *,
        dim_mask: Tensor | None = None,
        noise: Tensor | None = None,
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
        rtc: RtcGuide | None = None,
    ) -> Tensor:
        """batch + state (B, state_dim) -> action chunk (B, T, action_dim), normalized and padded.

        The prefix is encoded once; the cache is prepared for the DiT once; every Euler step reuses it.
        dim_mask (action_dim,) or (B, action_dim) bool marks the embodiment's real dims (None = all): the
        padded dims come back as exact zeros. noise (B, T, action_dim) defaults to a draw from `generator`
        (on CPU, then moved, so a seed gives the same chunk on any device). rtc: real-time chunking's
        guided sampling towards a committed prefix (`ervla.model.ervla.rtc`; None = the plain sampler).
        """
        out = self.backbone(batch, state, compute_lm_loss=False)
        seen = self.image_readout(out, batch)
        return self._sample(out, batch, state, dim_mask, noise, num_steps, generator, seen, rtc)

    @torch.no_grad()
    def predict(
        self,
        batch: dict[str, Tensor],
        state: Tensor,
        *,
        dim_mask: Tensor | None = None,
        noise: Tensor | None = None,
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
        rtc: RtcGuide | None = None,
    ) -> dict[str, Tensor]:
        """Like `sample_actions`, plus the choice branch from the same backbone pass (when it exists):
        {"actions" (B, T, D), "choice_actions" (B, T, D) best-scored candidate, "candidates" (B, N, T, D),
        "scores" (B, N)}, and with a goal head "goal" (B, D), its predicted normalized state change to the
        next grasp (a diagnostic: it never acts). With rtc the flow chunk is RTC-guided and the choice is
        prefix-consistent: the lowest score + rtc.cfg.choice_penalty * the candidate's `prefix_distance`
        ("scores" stay raw)."""
        out = self.backbone(batch, state, compute_lm_loss=False)
        seen = self.image_readout(out, batch)  # one readout for both heads
        chunk = self._sample(out, batch, state, dim_mask, noise, num_steps, generator, seen, rtc)
        result = {"actions": chunk}
        if self.choice_head is not None:
            cands, scores = self.choice_head(*self._choice_inputs(out, seen))
            if dim_mask is not None:
                cands = cands * dim_mask.to(cands).view(-1, 1, 1, cands.shape[-1])
            ranked = scores if rtc is None else scores + rtc.cfg.choice_penalty * prefix_distance(cands, rtc)
            result |= {"choice_actions": select(cands, ranked), "candidates": cands, "scores": scores}
        if self.goal_head is not None:
            result["goal"] = self.goal_head(seen if seen is not None else out.score_hidden)
        return result

    def _sample(
        self,
        out: BackboneOutput,
        batch: dict[str, Tensor],
        state: Tensor,
        dim_mask: Tensor | None,
        noise: Tensor | None,
        num_steps: int | None,
        generator: torch.Generator | None,
        seen: Tensor | None,
        rtc: RtcGuide | None = None,
    ) -> Tensor:
        """Euler-sample the DiT on the backbone pass `out`; `seen` = `image_readout` of it (None = none);
        rtc: guide the samples towards a committed prefix (`ervla.model.ervla.rtc`)."""
        B = state.shape[0]
        if noise is None:
            noise = torch.randn(B, self.cfg.horizon, self.cfg.action_dim, generator=generator)
        noise = noise.to(device=state.device, dtype=torch.float32)
        if dim_mask is not None:
            dim_mask = dim_mask.to(device=state.device, dtype=torch.bool)
            noise = noise * dim_mask.view(-1, 1, noise.shape[-1])
        ctx = self.dit_context(out, batch["attention_mask"])
        cond = self._dit_cond(seen)  # no_grad: nothing to insulate
        steps = self.cfg.flow.num_steps if num_steps is None else num_steps
        velocity = lambda x, t: self.dit(x, t, state, ctx, dim_mask, cond=cond).float()  # noqa: E731
        if rtc is not None:  # needs the DiT's gradient in x: the context stays detached (no_grad above)
            return rtc_euler_sample(velocity, noise, steps, rtc)  # eager: compile_dit covers no-grad only
        fast = lambda x, t: self._dit_velocity(x, t, state, ctx, dim_mask, cond)  # noqa: E731
        return euler_sample(fast, noise, steps)

    def compile_dit(self, backend: str = "inductor") -> bool:
        """Opt-in fast path: run the plain (no-RTC) sampler's DiT velocity calls through `torch.compile`
        (dynamic=False: each new batch size / prefix length compiles once, then reuses its graph; a chunk's
        Euler steps all share one shape). Compilation is lazy, so a failure (no C++ compiler, an
        unsupported op) shows at the first call: then this model falls back to eager with one warning.
        Returns False (and warns) when `torch.compile` itself refuses."""
        try:
            self._dit_compiled = torch.compile(self.dit.forward, dynamic=False, backend=backend)
        except Exception as e:  # any refusal means: stay eager, say why once
            self._compile_failed(e)
            return False
        return True

    def _compile_failed(self, e: Exception) -> None:
        self._dit_compiled = None
        logger.warning(
            "torch.compile of the DiT failed (%s: %s); running eager (drop --compile / policy.compile to "
            "silence this)",
            type(e).__name__, str(e).splitlines()[0] if str(e) else "",
        )  # fmt: skip

    def _dit_velocity(
        self,
        x: Tensor,
        t: Tensor,
        state: Tensor,
        ctx: DiTContext,
        dim_mask: Tensor | None,
        cond: Tensor | None,
    ) -> Tensor:
        """One Euler step's velocity: compiled when `compile_dit` is on and compiles, else eager."""
        fast = self._dit_compiled
        if fast is not None:
            try:
                return fast(x, t, state, ctx, dim_mask, cond=cond).float()
            except Exception as e:  # a failed compile: eager below recomputes (or re-raises)
                self._compile_failed(e)
        return self.dit(x, t, state, ctx, dim_mask, cond=cond).float()

    def _dit_cond(self, seen: Tensor | None) -> Tensor | None:
        """Readout features (B, F) -> the DiT's extra AdaLN conditioning (B, H_dit)."""
        return None if seen is None else self.readout_dit(seen)

    def _choice_inputs(self, out: BackboneOutput, seen: Tensor | None) -> tuple[Tensor, Tensor]:
        """Action-query (B, T, H) and score (B, H) states, plus the readout's projection when there is one."""
        if seen is None:
            return out.action_query_hidden, out.score_hidden
        extra = self.readout_choice(seen).to(out.hidden.dtype)
        return out.action_query_hidden + extra.unsqueeze(1), out.score_hidden + extra

    # ------------------------------------------------------------------------------------------------
    # persistence: one folder = config + HF backbone checkpoint + heads

    def heads_state_dict(self) -> dict[str, Tensor]:
        """DiT + choice head parameters (everything outside the backbone)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("backbone.")}

    def save_pretrained(self, path: str | Path) -> None:
        """folder/ervla_config.json, folder/ervla_heads.safetensors, folder/backbone/ (HF checkpoint)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.backbone.save_pretrained(path / BACKBONE_DIR)
        heads = {k: v.detach().cpu().contiguous() for k, v in self.heads_state_dict().items()}
        save_file(heads, path / HEADS_FILE)
        self.cfg.save(path / CONFIG_FILE)
        honour_umask(path)  # safetensors' save_file writes 0600 files

    @classmethod
    def from_pretrained(cls, path: str | Path, torch_dtype: str | None = None) -> ERVLA:
        """Inverse of `save_pretrained`; torch_dtype overrides the backbone dtype (e.g. "float32" on CPU)."""
        path = Path(path)
        if not (path / CONFIG_FILE).is_file():
            raise FileNotFoundError(
                f"{path} has no {CONFIG_FILE}; point to a folder written by save_pretrained"
            )
        cfg = ERVLAConfig.load(path / CONFIG_FILE)
        bb_cfg = replace(cfg.backbone, model_id=str(path / BACKBONE_DIR))
        if torch_dtype is not None:
            bb_cfg = replace(bb_cfg, torch_dtype=torch_dtype)
        cfg = replace(cfg, backbone=bb_cfg)
        model = cls(cfg, VLMBackbone.from_pretrained(bb_cfg))
        check_safetensors(path / HEADS_FILE)  # a truncated file is one line naming it
        heads = load_file(path / HEADS_FILE)
        check_state_dict(  # keys and shapes, before load_state_dict would raise through torch internals
            path / HEADS_FILE,
            {k: tuple(v.shape) for k, v in heads.items()},
            {k: tuple(v.shape) for k, v in model.heads_state_dict().items()},
            str(path / CONFIG_FILE),
        )
        model.load_state_dict(heads, strict=False)  # the backbone's weights came through its own loader
        return model
