"""The position-keeping image readout (`model.readout.kind="grid"`): off by default it is the paper's model;
on, a fresh one changes nothing, it tells where things are (a mean pool cannot), it reads only image tokens,
gradients reach the VLM unless insulated, packing and persistence keep it."""

from __future__ import annotations

import copy

import pytest
import torch
from tests.model.conftest import TWO_VIEWS

from ervla.model.config import tiny
from ervla.model.ervla.model import ERVLA, LOSS_KEYS
from ervla.model.ervla.readout import GridReadout, ReadoutConfig
from ervla.model.vlm.packing import PackingConfig, pack_batch
from ervla.model.vlm.processor import ProcessorConfig

T, D = 4, 60
VIEWS = TWO_VIEWS
GRID = ReadoutConfig(kind="grid", grid=2, channels=4, hidden=16)


@pytest.fixture
def batch(two_view_batch):
    return two_view_batch


def build(backbone, backbone_cfg, readout: ReadoutConfig = GRID, **kw) -> ERVLA:
    torch.manual_seed(0)
    proc = ProcessorConfig(views=VIEWS, p_cot=0.0)
    return ERVLA(tiny(backbone=backbone_cfg, processor=proc, readout=readout, **kw), backbone)


def wake(model: ERVLA) -> ERVLA:
    """Perturb the zero-initialized DiT / projections so dependences show."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if not name.startswith("backbone."):
                p.add_(0.05 * torch.randn_like(p))
    return model


def data(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "state": torch.randn(n, D, generator=g),
        "actions": torch.randn(n, T, D, generator=g),
        "noise": torch.randn(n, T, D, generator=g),
        "t": torch.rand(n, generator=g),
    }


def losses(model: ERVLA, batch, d) -> dict[str, torch.Tensor]:
    return model(batch, d["state"], d["actions"], noise=d["noise"], t=d["t"])


def test_readout_needs_a_fixed_view_order(tiny_backbone_cfg):
    with pytest.raises(ValueError, match=r"processor\.views"):
        tiny(backbone=tiny_backbone_cfg, readout=GRID)
    with pytest.raises(ValueError, match=r"readout\.kind"):
        ReadoutConfig(kind="keypoints")


def test_fresh_readout_changes_nothing(tiny_backbone, tiny_backbone_cfg, batch):
    """Zero-initialized projections: the same heads with and without a readout give the same losses and
    actions (so switching it on starts from the paper's model)."""
    plain = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, ReadoutConfig())
    wake(plain)
    grid = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg)
    assert plain.readout is None and grid.readout is not None
    missing = grid.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith(("readout.", "readout_")) for k in missing)
    d = data(3)
    with torch.no_grad():
        a, b = losses(plain.eval(), batch, d), losses(grid.eval(), batch, d)
        for key in LOSS_KEYS:
            torch.testing.assert_close(b[key], a[key], rtol=0, atol=1e-6, msg=key)
        pa = plain.predict(batch, d["state"], noise=d["noise"])
        pb = grid.predict(batch, d["state"], noise=d["noise"])
    for key in ("actions", "choice_actions"):
        torch.testing.assert_close(pb[key], pa[key], rtol=0, atol=1e-6, msg=key)


def test_grid_readout_keeps_position():
    """Moving a token's content to another cell changes the readout; a mean pool of the same tokens would
    not. Text positions do not enter."""
    torch.manual_seed(0)
    H = 8
    readout = GridReadout(ReadoutConfig(kind="grid", grid=2, channels=4, hidden=16), H, num_views=1)
    hidden = torch.randn(1, 20, H)
    image = torch.zeros(1, 20, dtype=torch.bool)
    image[0, 2:18] = True  # one 4 x 4 image between text tokens
    owner = torch.zeros(1, 20, dtype=torch.long)
    base = readout(hidden, image, owner, [(4, 4)], 1)
    moved = hidden.clone()
    moved[0, [2, 17]] = hidden[0, [17, 2]]  # swap the top-left and bottom-right cells
    torch.testing.assert_close(moved[0, image[0]].mean(0), hidden[0, image[0]].mean(0))
    assert (readout(moved, image, owner, [(4, 4)], 1) - base).abs().max() > 1e-3
    text = hidden.clone()
    text[0, [0, 1, 18, 19]] += 5.0
    torch.testing.assert_close(readout(text, image, owner, [(4, 4)], 1), base, rtol=0, atol=0)


def test_a_grid_finer_than_the_tokens_is_named_once(caplog):
    """readout.grid=8 on a 4 x 4 token grid pools each token into 2 x 2 equal cells: the user is told, once,
    and told the fix; a grid the tokens can fill says nothing."""
    H = 8
    hidden = torch.randn(1, 16, H)
    image = torch.ones(1, 16, dtype=torch.bool)
    owner = torch.zeros(1, 16, dtype=torch.long)
    fine = GridReadout(ReadoutConfig(kind="grid", grid=8, channels=2, hidden=4), H, num_views=1)
    cells = torch.nn.functional.adaptive_avg_pool2d(torch.arange(16.0).view(1, 1, 4, 4), (8, 8))
    assert cells.unique().numel() == 16  # 64 cells, 16 distinct: each token repeated
    with caplog.at_level("WARNING", logger="ervla.model.ervla.readout"):
        fine(hidden, image, owner, [(4, 4)], 1)
        fine(hidden, image, owner, [(4, 4)], 1)
    coarse = [r for r in caplog.records if "readout.grid=8 is finer" in r.getMessage()]
    assert len(coarse) == 1 and "readout.grid <= 4" in coarse[0].getMessage()
    caplog.clear()
    with caplog.at_level("WARNING", logger="ervla.model.ervla.readout"):
        GridReadout(ReadoutConfig(kind="grid", grid=4, channels=2, hidden=4), H, 1)(
            hidden, image, owner, [(4, 4)], 1
        )
    assert not caplog.records


def test_samples_without_the_configured_views_get_no_readout():
    """A sample holding one image where two views are configured (auxiliary VQA) reads zeros and sends
    no gradient into its tokens; the other sample is unaffected."""
    torch.manual_seed(0)
    readout = GridReadout(ReadoutConfig(kind="grid", grid=1, channels=2, hidden=4), 8, num_views=2)
    with torch.no_grad():
        readout.mlp[0].bias.add_(1.0)  # so a zero input would not read as zero output by itself
    hidden = torch.randn(2, 8, 8, requires_grad=True)
    image = torch.zeros(2, 8, dtype=torch.bool)
    image[0, :8] = True  # sample 0: two 2 x 2 images
    image[1, :4] = True  # sample 1: one 2 x 2 image
    owner = torch.arange(2).view(-1, 1).expand(2, 8)
    out = readout(hidden, image, owner, [(2, 2)] * 3, 2)
    assert torch.equal(out[1], torch.zeros(4)) and out[0].abs().sum() > 0
    out.sum().backward()
    assert hidden.grad[1].abs().sum() == 0 and hidden.grad[0].abs().sum() > 0


@pytest.mark.parametrize("insulation", [False, True])
def test_flow_gradient_reaches_the_vlm_through_the_readout_unless_insulated(
    tiny_backbone, tiny_backbone_cfg, batch, insulation
):
    model = wake(build(tiny_backbone, tiny_backbone_cfg, choice=False, knowledge_insulation=insulation))
    model.train()
    d = data(3)
    # only the readout path: no cache keys / values reach the DiT (an empty-prefix view is not possible,
    # so compare the VLM gradient with the readout's projection on and zeroed)
    grads = []
    for scale in (1.0, 0.0):
        model.zero_grad()
        with torch.no_grad():
            model.readout_dit.weight.mul_(scale)
        losses(model, batch, d)["flow"].backward()
        assert model.readout.cell.weight.grad is not None
        grads.append(model.backbone.vlm.model.visual.patch_embed.proj.weight.grad)
    if insulation:
        assert grads[0] is None and grads[1] is None
    else:
        assert (grads[0] - grads[1]).abs().max() > 0  # the readout adds its own path into the tower


def test_packed_readout_equals_unpacked(tiny_backbone, tiny_backbone_cfg, batch):
    model = wake(build(tiny_backbone, tiny_backbone_cfg)).eval()
    d = data(3)
    budget = int(batch["attention_mask"][:2].sum())
    packed, stats = pack_batch(batch, PackingConfig(max_tokens=budget), extras=d)
    assert stats.n_rows < 3 and stats.n_packed == 3
    with torch.no_grad():
        ref = model.image_readout(model.backbone(batch, d["state"]), batch)
        got = model.image_readout(model.backbone(packed, packed["state"]), packed)
    torch.testing.assert_close(got, ref[packed["sample_index"]], rtol=1e-4, atol=1e-5)
    assert ref.abs().sum() > 0


def test_readout_round_trips(tiny_backbone, tiny_backbone_cfg, batch, tmp_path):
    model = wake(build(tiny_backbone, tiny_backbone_cfg)).eval()
    model.save_pretrained(tmp_path / "ckpt")
    back = ERVLA.from_pretrained(tmp_path / "ckpt").eval()
    assert back.cfg.readout == GRID
    d = data(3)
    with torch.no_grad():
        a = model.predict(batch, d["state"], noise=d["noise"])
        b = back.predict(batch, d["state"], noise=d["noise"])
    for key in ("actions", "choice_actions"):
        torch.testing.assert_close(b[key], a[key], rtol=0, atol=1e-6, msg=key)
