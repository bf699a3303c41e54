"""The dense auxiliary token loss of `vlm pretrain` (`ervla.vlm.token_labels`) and the vision learning rate:
off is today's step, the labels follow the simulator's segmentation token by token, the loss's gradient
reaches the vision path and no LM layer, the head is never saved, and the LR groups are what the flags say."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ervla.data.vqa import VqaCorpus
from ervla.vlm.corpus import KnowledgeDataConfig, build_split
from ervla.vlm.pretrain import (
    PretrainConfig,
    TokenAux,
    Vlm,
    collate,
    forward_logits,
    lm_loss,
    optimizer_groups,
    pretrain,
    token_aux,
    training_loss,
)
from ervla.vlm.token_labels import (
    COLOUR_CLASSES,
    IDENTITY_CLASSES,
    OWNERS_FILE,
    SceneOwners,
    TokenHead,
    corpus_owners,
    token_labels,
)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def train_split(tmp_path_factory) -> Path:
    """A training split of 3 scenes (what `vlm pretrain` trains on; a subset of each scene's questions)."""
    out = tmp_path_factory.mktemp("knowledge") / "train"
    build_split(out, "train", KnowledgeDataConfig(train_scenes=3, seed=51))
    return out


def _record(rng: np.random.Generator) -> dict:
    images = {v: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for v in ("front", "wrist")}
    return {
        "id": "train000000",
        "images": images,
        "views": ["front", "wrist"],
        "qa": [("What is it?", "a can")],
    }


def test_token_labels_follow_a_hand_built_segmentation_in_the_batchs_token_order(tiny_backbone_dir):
    """Front view: a red can over the top-left token's window and a lemon over the bottom-right one's;
    wrist view: the lemon over token (1, 2). Every other token is background, a sliver below min_pixels
    too; the labels line up with the batch's image tokens (views in order, raster order within)."""
    vlm = Vlm.load(tiny_backbone_dir)
    rec = _record(np.random.default_rng(0))
    batch = collate(vlm, [rec], 128 * 128)
    merge = int(vlm.model.config.vision_config.spatial_merge_size)
    grids = [(int(t[1]) // merge, int(t[2]) // merge) for t in batch["image_grid_thw"]]
    gh, gw = grids[0]
    ch, cw = 128 // gh, 128 // gw
    front = np.full((128, 128), -1, np.int16)
    front[:ch, :cw] = 0  # red can
    front[-ch:, -cw:] = 1  # lemon
    front[:2, -2:] = 0  # 4 pixels of the can in the top-right token: below min_pixels
    wrist = np.full((128, 128), -1, np.int16)
    wrist[ch : 2 * ch, 2 * cw : 3 * cw] = 1
    scene = SceneOwners({"front": front, "wrist": wrist}, ("can/red", "fruit/lemon"))
    colour, ident = token_labels([scene], [rec["views"]], grids, min_pixels=6)
    n_img = int((batch["input_ids"] == vlm.adapter.image_token_id).sum())
    assert len(colour) == len(ident) == n_img == 2 * gh * gw
    want_c, want_i = np.zeros(2 * gh * gw, int), np.zeros(2 * gh * gw, int)
    want_c[0], want_i[0] = COLOUR_CLASSES.index("red"), IDENTITY_CLASSES.index("red can")
    want_c[gh * gw - 1], want_i[gh * gw - 1] = COLOUR_CLASSES.index("yellow"), IDENTITY_CLASSES.index("lemon")
    want_c[gh * gw + gw + 2], want_i[gh * gw + gw + 2] = (
        COLOUR_CLASSES.index("yellow"),
        IDENTITY_CLASSES.index("lemon"),
    )
    assert colour.tolist() == want_c.tolist() and ident.tolist() == want_i.tolist()


def test_rendered_owner_maps_are_the_corpus_scenes_segmentation(train_split, tmp_path, monkeypatch):
    """The owner maps `corpus_owners` renders for a training corpus are its records' scenes: the images
    re-render as the stored frames (JPEG apart), every box answer of a record is the box of that object's
    owned pixels, and a second call reads the cache without rendering."""
    from ervla.envs.tabletop.catalog import CATALOG
    from ervla.envs.tabletop.vqa import grid_box
    from ervla.vlm import segmentation
    from ervla.vlm.probe import BOX_A, BOX_Q
    from ervla.vlm.segmentation import render_labelled
    from ervla.vlm.token_labels import scene_config_from

    corpus = VqaCorpus(train_split)
    cache = tmp_path / OWNERS_FILE
    owners = corpus_owners(corpus, cache)
    data = corpus.meta["data"]
    boxes_checked = 0
    for r in range(corpus.num_records):
        rec = corpus.record(r)
        i = int(rec["id"][len("train") :])
        s = owners[i]
        again = render_labelled("train", i, int(data["seed"]), scene_config_from(data))
        for v in rec["views"]:
            assert np.abs(again.scene.images[v].astype(int) - rec["images"][v]).mean() < 3.0
            np.testing.assert_array_equal(s.owners[v], again.owners[v])
        for q, a in rec["qa"]:
            m = BOX_Q.match(q)
            if m and BOX_A.match(a):
                k, view = [CATALOG[c].name for c in s.kinds].index(m.group(1)), m.group(2)
                ys, xs = np.nonzero(s.owners[view] == k)
                H, W = s.owners[view].shape
                box = grid_box(np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float), H, W)
                assert list(box) == [int(x) for x in BOX_A.match(a).groups()], (q, a, box)
                boxes_checked += 1
    assert boxes_checked > 0
    monkeypatch.setattr(
        segmentation, "render_labelled", lambda *a, **k: pytest.fail("rendered despite the cache")
    )
    cached = corpus_owners(corpus, cache)
    assert set(cached) == set(owners)
    for i in owners:
        assert cached[i].kinds == owners[i].kinds
        for v in owners[i].owners:
            np.testing.assert_array_equal(cached[i].owners[v], owners[i].owners[v])
            # its own (H, W) map, not a view into a decompressed copy of the whole cache (one per map:
            # 400 scenes x 2 views held 20 GB and were killed for memory)
            assert cached[i].owners[v].flags.owndata


def test_zero_weight_builds_nothing_and_steps_on_the_lm_loss_alone(tiny_backbone_dir, train_split, tmp_path):
    """aux_weight 0 (the default): no head, no owner maps rendered, and the step's loss is today's LM loss
    bit for bit; vision_lr None keeps the trainer's two parameter groups at lr."""
    from ervla.train.build import param_groups

    vlm = Vlm.load(tiny_backbone_dir)
    cfg = PretrainConfig(out=str(tmp_path))
    corpus = VqaCorpus(train_split)
    assert token_aux(vlm, cfg, corpus) is None
    assert not (tmp_path / "corpora" / OWNERS_FILE).exists()
    rec = corpus.record(0)
    batch = collate(vlm, [rec], 128 * 128)
    loss, stats = training_loss(vlm, batch, None, [rec])
    assert stats == {} and torch.equal(loss, lm_loss(forward_logits(vlm, batch), batch["labels"]))
    groups, today = optimizer_groups(vlm.model, cfg), param_groups(vlm.model, cfg.weight_decay)
    assert len(groups) == len(today)
    for g, t in zip(groups, today, strict=True):
        assert [id(p) for p in g["params"]] == [id(p) for p in t["params"]]
        assert g["weight_decay"] == t["weight_decay"] and g["peak_lr"] == cfg.lr


def test_vision_lr_splits_off_exactly_the_vision_tower_and_merger(tiny_backbone_dir):
    vlm = Vlm.load(tiny_backbone_dir)
    cfg = PretrainConfig(lr=1e-3, vision_lr=5e-3, weight_decay=0.1)
    head = TokenHead(int(vlm.model.config.get_text_config().hidden_size))
    groups = optimizer_groups(vlm.model, cfg, head)
    names = {id(p): n for n, p in vlm.model.named_parameters()}
    names |= {id(p): f"head.{n}" for n, p in head.named_parameters()}
    seen = [id(p) for g in groups for p in g["params"]]
    assert sorted(seen) == sorted(names) and len(seen) == len(set(seen))  # every parameter once
    for g in groups:
        for p in g["params"]:
            n = names[id(p)]
            want = 5e-3 if n.startswith("model.visual.") else 1e-3
            assert g["peak_lr"] == want, n
            assert g["weight_decay"] == (0.1 if p.ndim >= 2 else 0.0), n
    assert any(n.startswith("model.visual.merger") for n in names.values())


def test_aux_gradient_reaches_the_merger_and_tower_and_no_lm_layer(tiny_backbone_dir):
    """The auxiliary loss alone: nonzero gradient on the merger, the patch embedding and the tower's
    blocks; none on the LM (its layers, embeddings, head) nor on the deepstack mergers, which feed LM
    layers, not the LM's input."""
    vlm = Vlm.load(tiny_backbone_dir)
    rec = _record(np.random.default_rng(1))
    batch = collate(vlm, [rec], 128 * 128)
    merge = int(vlm.model.config.vision_config.spatial_merge_size)
    own = {v: np.full((128, 128), -1, np.int16) for v in rec["views"]}
    own["front"][:40, :40] = 0
    aux = TokenAux(
        TokenHead(int(vlm.model.config.get_text_config().hidden_size)),
        1.0,
        {0: SceneOwners(own, ("can/red",))},
        "train",
        merge,
        6,
    )
    _, stats = training_loss(vlm, batch, aux, [rec])
    vlm.model.zero_grad(set_to_none=True)
    from ervla.vlm.token_labels import lm_image_tokens

    out = vlm.model(
        input_ids=batch["input_ids"],
        attention_mask=batch["attention_mask"],
        **vlm.adapter.model_inputs(batch),
        use_cache=False,
        output_hidden_states=True,
    )
    tokens = lm_image_tokens(out.hidden_states, batch["input_ids"], int(vlm.adapter.image_token_id))
    aux_loss, _ = aux.head.loss(tokens, *aux.labels([rec], batch))
    aux_loss.backward()
    moved = {n for n, p in vlm.model.named_parameters() if p.grad is not None and p.grad.abs().max() > 0}
    assert moved and all(n.startswith("model.visual.") and "deepstack" not in n for n in moved), moved
    assert any(".merger." in n for n in moved) and any("patch_embed" in n for n in moved)
    assert any(".blocks." in n for n in moved)
    assert set(stats) == {"lm", "aux", "colour_acc", "identity_acc"}


def test_pretrain_with_aux_saves_a_backbone_without_the_head(tiny_backbone_dir, tmp_path):
    """aux_weight > 0: the owner maps are rendered once into <out>/corpora/, the report has the token loss
    curve, and the saved backbone holds exactly the base's tensors (no head) and loads as ERVLA's backbone."""
    from safetensors import safe_open

    from ervla.model.vlm.backbone import BackboneConfig, VLMBackbone

    cfg = PretrainConfig(
        out=str(tmp_path / "vlm"), base=str(tiny_backbone_dir), data=KnowledgeDataConfig(train_scenes=3,
        eval_scenes=1, seed=61), steps=3, batch_size=2, warmup_steps=1, eval_every=0, eval_questions=4,
        eval_boxes=0, eval_batch=4, aux_weight=0.5, vision_lr=3e-3,
    )  # fmt: skip
    report = pretrain(cfg)
    assert (tmp_path / "vlm" / "corpora" / OWNERS_FILE).is_file()
    curve = report["aux_curve"]
    assert len(curve) == 1 and np.isfinite(curve[0]["aux"]) and np.isfinite(curve[0]["lm"])
    assert report["config"]["aux_weight"] == 0.5 and report["config"]["vision_lr"] == 3e-3

    def keys(folder: Path) -> set[str]:
        out = set()
        for f in sorted(folder.glob("*.safetensors")):
            with safe_open(str(f), "pt") as z:
                out |= set(z.keys())
        return out

    folder = Path(report["backbone"])
    assert keys(folder) == keys(Path(tiny_backbone_dir))
    backbone = VLMBackbone.from_pretrained(
        BackboneConfig(model_id=str(folder), torch_dtype="float32", action_horizon=4)
    )
    assert backbone.num_layers >= 1


def test_aux_on_a_corpus_without_simulator_scenes_names_the_fix(tiny_backbone_dir, train_split, tmp_path):
    import shutil

    plain = tmp_path / "mine"
    shutil.copytree(train_split, plain)
    (plain / "vqa_meta.json").write_text(json.dumps({"name": "mine"}))
    vlm = Vlm.load(tiny_backbone_dir)
    cfg = dataclasses.replace(PretrainConfig(out=str(tmp_path / "out")), aux_weight=1.0)
    with pytest.raises(ValueError, match="--aux-weight 0"):
        token_aux(vlm, cfg, VqaCorpus(plain))


def test_balanced_token_loss_weighs_object_and_background_tokens_half_each():
    torch.manual_seed(0)
    tokens = torch.randn(10, 8)
    colour = torch.tensor([0] * 9 + [COLOUR_CLASSES.index("red")])
    ident = torch.tensor([0] * 9 + [IDENTITY_CLASSES.index("red can")])
    for balanced in (True, False):
        head = TokenHead(8, balanced)
        loss, _ = head.loss(tokens, colour, ident)
        lc, li = head.colour(tokens), head.identity(tokens)
        ce = 0.5 * (
            torch.nn.functional.cross_entropy(lc, colour, reduction="none")
            + torch.nn.functional.cross_entropy(li, ident, reduction="none")
        )
        want = 0.5 * (ce[9] + ce[:9].mean()) if balanced else ce.mean()
        torch.testing.assert_close(loss, want)


def test_pretrain_config_refuses_a_negative_aux_weight_and_vision_lr():
    with pytest.raises(ValueError, match="aux_weight"):
        PretrainConfig(aux_weight=-1.0)
    with pytest.raises(ValueError, match="vision_lr"):
        PretrainConfig(vision_lr=0.0)
