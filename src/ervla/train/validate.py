"""Validation on fixed held-out slots: the deployed /no_cot pass ("val/..."), then, when the model learns
CoT, the teacher-forced /cot pass ("val/cot/...": the ground-truth CoT in the prompt, and its token
accuracy). Generated /cot is not run here (it costs a full generation per sample): `ervla eval --mode cot`
measures it. The caller puts the whole deployed weights in place (`Strategy.validation_params`, the EMA)."""

from __future__ import annotations

from typing import Any

import torch

from ervla.data.corpus import MixtureDataset
from ervla.model.ervla.choice import candidate_errors
from ervla.model.vlm.processor import ErvlaProcessor
from ervla.train.config import TrainConfig
from ervla.train.loader import GOAL_KEYS, MODEL_KEYS, MicroBatches, seed_of, to_device


class Validator:
    """`Validator(...)(model)` -> {"val/action_mae", "val/choice_mae", "val/score_err", "val/loss", ...},
    averaged over the ranks (a collective: every rank calls it)."""

    def __init__(self, cfg: TrainConfig, acc: Any, processor: ErvlaProcessor, data: MixtureDataset, per: int):
        self.cfg, self.acc, self.processor, self.data, self.per = cfg, acc, processor, data, per
        self.rank, self.world = acc.process_index, acc.num_processes

    @torch.no_grad()
    def __call__(self, model: torch.nn.Module) -> dict[str, float]:
        model.eval()
        result = self._pass(model, force_cot=False, prefix="val/")
        if model.cfg.cot and model.cfg.processor.p_cot > 0:
            result |= self._pass(model, force_cot=True, prefix="val/cot/")
            result["val/cot_token_acc"] = result.pop("val/cot/token_acc")
        result.pop("val/token_acc", None)  # /no_cot has no CoT labels
        model.train()
        return result

    def _pass(self, model: torch.nn.Module, force_cot: bool, prefix: str) -> dict[str, float]:
        """Fixed held-out slots: action MAE of the sampled chunk, choice MAE, score error, loss, CoT acc."""
        ds = MicroBatches(
            self.data, self.processor, self.rank, self.world, self.per, train=False, force_cot=force_cot
        )
        names = ("action_mae", "choice_mae", "score_err", "loss")
        tot = dict.fromkeys((*names, "correct", "total"), 0.0)
        for k in range(self.cfg.val.batches):
            batch = to_device(ds[k], self.acc.device)
            gen = torch.Generator().manual_seed(seed_of(self.cfg.seed, k, self.rank, 0xA1))
            for n, v in self._batch(model, batch, gen).items():
                tot[n] += v
        n = max(1, self.cfg.val.batches)
        vals = [tot[k] / n for k in names] + [int(tot["correct"]), int(tot["total"])]
        red = self.acc.reduce(torch.tensor(vals, dtype=torch.float64, device=self.acc.device), "sum")
        red = red.tolist()
        result = {prefix + k: red[i] / self.world for i, k in enumerate(names)}
        result[prefix + "token_acc"] = red[-2] / red[-1] if red[-1] > 0 else float("nan")
        return result

    def _batch(self, model: torch.nn.Module, batch: dict[str, Any], gen: torch.Generator) -> dict[str, float]:
        """One batch's action MAE, loss, (with a choice head) choice MAE and score error, and its correct /
        total next-token predictions on the CoT labels (teacher-forced batches have them)."""
        inputs = {n: v for n, v in batch.items() if n not in MODEL_KEYS}
        target, mask = batch["actions"], batch["action_mask"]
        with self.acc.autocast():
            out = model.predict(
                inputs, batch["state"], dim_mask=mask.any(1), generator=gen, num_steps=self.cfg.val.num_steps
            )
            goal = {k: batch[k] for k in GOAL_KEYS if k in batch}  # data.sample.goal's targets
            losses = model(inputs, batch["state"], target, mask, generator=gen, **goal)
            hidden = model.backbone(inputs, batch["state"], compute_lm_loss=False).hidden
        w = mask.float()
        denom = w.sum().clamp_min(1)
        got = {"action_mae": float(((out["actions"].float() - target).abs() * w).sum() / denom)}
        got["loss"] = float(losses["loss"])
        if "choice_actions" in out:
            got["choice_mae"] = float(((out["choice_actions"].float() - target).abs() * w).sum() / denom)
            errs = candidate_errors(out["candidates"].float(), target, mask)
            got["score_err"] = float((out["scores"].float() - errs).abs().mean())
        labels = inputs["labels"][:, 1:]
        sel = labels != -100
        if sel.any():
            logits = model.backbone.vlm.get_output_embeddings()(hidden[:, :-1][sel])
            got["correct"] = int((logits.argmax(-1) == labels[sel]).sum())
            got["total"] = int(sel.sum())
        return got
