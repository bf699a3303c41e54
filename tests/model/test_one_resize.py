"""Each image is resampled once on its way to the vision tower (issue 25), in training (build_sample ->
processor, the trainer's path) and at inference (the processor on a raw frame, the policy's path), for
every family whose image processor does not tile. Before, a frame was shrunk by the data pipeline (the
cap), again by the processor (the cap, a no-op by then) and then by the family's image processor (its patch
grid or input size), and an augmented one was resampled once more for the crop.

Images that needed no cap come out as before, bit for bit: the family's image processor resampled them
alone, with its own filter, which is now the one resize's filter."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image, ImageEnhance

from ervla.data.images import AugmentConfig, ImageAugment, draw_augment, fit_max_pixels, resize_to_max_pixels
from ervla.data.normalize import Normalizer
from ervla.data.samples import SampleConfig, build_sample, sample_stats
from ervla.model.vlm.adapters.qwen import grid_size
from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
from ervla.model.vlm.tiny import build_tiny_family

ONE_RESIZE = ("qwen3_vl", "qwen2_5_vl", "paligemma", "gemma3", "llava", "internvl")  # no tiling
FAMILIES = (*ONE_RESIZE, "idefics3")  # Idefics3 resizes to its longest edge and tiles, itself
CAP = 48 * 64  # the tests' max_image_pixels


@pytest.fixture(scope="module", params=FAMILIES)
def proc(request, tmp_path_factory) -> tuple[str, ErvlaProcessor]:
    name = request.param
    path = build_tiny_family(tmp_path_factory.mktemp(name), name)
    return name, ErvlaProcessor.from_pretrained(path, ProcessorConfig(max_image_pixels=CAP), action_horizon=4)


def frame(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def old_pixels(p: ErvlaProcessor, name: str, img: np.ndarray) -> dict[str, torch.Tensor]:
    """What the processor fed the model before (inference): the cap by PIL, then the family's own image
    processor with its resize on, called as each adapter called it."""
    img = np.asarray(resize_to_max_pixels(Image.fromarray(img), CAP))
    ip = p.image_processor
    if name.startswith("qwen"):
        size = ip.size
        shortest = min(
            (size.get("shortest_edge") if isinstance(size, dict) else size.shortest_edge) or 0, CAP
        )
        return ip(
            [img],
            size={"shortest_edge": shortest or None, "longest_edge": CAP},
            input_data_format="channels_last",
            return_tensors="pt",
        )
    pil = [Image.fromarray(img)]
    if name == "gemma3":
        return ip(pil, do_pan_and_scan=False, return_tensors="pt")
    if name == "idefics3":
        return ip([pil], return_tensors="pt", return_row_col_info=True)
    return ip(pil, return_tensors="pt")


def own_tiles(name: str, old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """Idefics3's (1, tiles_max, 3, H, W) padded batch as the processor keeps it: the image's own tiles."""
    return old[0, : new.shape[0]] if name == "idefics3" else old


def resamples(monkeypatch) -> list[tuple]:
    """Every PIL resize that changes an image's pixels (a resize to the same size and box is a copy)."""
    calls: list[tuple] = []
    real = Image.Image.resize

    def counting(self, size, *args, **kwargs):
        box = kwargs.get("box", args[1] if len(args) > 1 else None)
        if tuple(size) != self.size or (box is not None and tuple(box) != (0, 0, *self.size)):
            calls.append((self.size, tuple(size)))
        return real(self, size, *args, **kwargs)

    monkeypatch.setattr(Image.Image, "resize", counting)
    return calls


def request(images: dict, augment: dict | None = None) -> dict:
    return {"images": images, "instruction": "pick the cube", "cot": None, "augment": augment or {}}


@pytest.mark.parametrize("hw", [(40, 56), (45, 61), (30, 90)])  # under the cap: on and off the grid
def test_a_frame_under_the_cap_is_processed_bit_identically(proc, hw):
    name, p = proc
    img = frame(*hw)
    new = p([request({"front": img})], train=False)
    old = old_pixels(p, name, img)
    assert torch.equal(new["pixel_values"], own_tiles(name, old["pixel_values"], new["pixel_values"]))
    if "image_grid_thw" in old:
        assert torch.equal(new["image_grid_thw"], old["image_grid_thw"])


@pytest.mark.parametrize("hw", [(120, 160), (97, 211)])  # above the cap
def test_a_frame_above_the_cap_keeps_its_token_count(proc, hw):
    """One resample instead of two changes pixel values a little, never the image-token count."""
    name, p = proc
    img = frame(*hw)
    new = p([request({"front": img})], train=False)
    old = old_pixels(p, name, img)
    assert new["pixel_values"].shape == own_tiles(name, old["pixel_values"], new["pixel_values"]).shape
    if "image_grid_thw" in old:
        assert torch.equal(new["image_grid_thw"], old["image_grid_thw"])


@pytest.mark.parametrize("hw", [(120, 160), (45, 61)])
def test_inference_resamples_each_image_once(proc, hw, monkeypatch):
    name, p = proc
    size = p.adapter.image_size(*hw, CAP)
    calls = resamples(monkeypatch)
    p([request({"front": frame(*hw), "wrist": frame(*hw, seed=1)})], train=False)
    if name in ONE_RESIZE:
        assert len(calls) == 2 * (size != hw), calls  # one per image, none for a frame already at its size
    else:
        assert len(calls) >= 2, calls  # Idefics3's own tiling resamples


@pytest.mark.parametrize("hw", [(120, 160), (45, 61)])
def test_training_resamples_each_image_once(proc, hw, monkeypatch):
    """The trainer's path: a corpus frame -> build_sample (crop and photometric draws) -> the processor."""
    name, p = proc
    acts, states = np.zeros((6, 3), np.float32), np.zeros((6, 3), np.float32)
    cfg = SampleConfig(horizon=4, width=8)
    norm = Normalizer(sample_stats([(acts + np.arange(6)[:, None], states + 1)], cfg))
    row = {"images": {"front": frame(*hw), "wrist": frame(*hw, seed=1)}, "instruction": "pick", "frame": 0}
    sample = build_sample(row, acts, states, norm, cfg, np.random.default_rng(3), train=True)
    assert all(
        v.shape[:2] == hw for v in sample["images"].values()
    )  # as decoded: the data layer resizes none
    calls = resamples(monkeypatch)
    batch = p([sample], train=True, rng=np.random.default_rng(0))
    if name in ONE_RESIZE:
        assert len(calls) == 2, calls  # the crop and the resize in one pass, per image
        eval_batch = p([request(sample["images"])], train=False)
        assert (
            batch["pixel_values"].shape == eval_batch["pixel_values"].shape
        )  # training's size = inference's


def old_augment_image(image: np.ndarray, cfg: AugmentConfig, max_pixels: int, rng) -> np.ndarray:
    """`ervla.data.samples.augment_image` before the resize moved to the processor, verbatim."""
    img = resize_to_max_pixels(Image.fromarray(np.asarray(image, dtype=np.uint8)), max_pixels)
    if not cfg.enabled or rng is None:
        return np.asarray(img)
    u = rng.random(6)
    w, h = img.size
    if cfg.crop_scale < 1.0:
        cw, ch = max(1, round(w * cfg.crop_scale)), max(1, round(h * cfg.crop_scale))
        x0, y0 = int(u[0] * (w - cw + 1)), int(u[1] * (h - ch + 1))
        img = img.crop((x0, y0, x0 + cw, y0 + ch)).resize((w, h), Image.Resampling.BILINEAR)
    img = ImageEnhance.Brightness(img).enhance(1.0 + cfg.brightness * (2 * u[2] - 1))
    img = ImageEnhance.Contrast(img).enhance(1.0 + cfg.contrast * (2 * u[3] - 1))
    img = ImageEnhance.Color(img).enhance(1.0 + cfg.saturation * (2 * u[4] - 1))
    shift = cfg.hue * (2 * u[5] - 1)
    if shift:
        hsv = np.asarray(img.convert("HSV")).copy()
        hsv[..., 0] = (hsv[..., 0].astype(np.int16) + round(shift * 255)) % 256
        img = Image.fromarray(hsv, "HSV").convert("RGB")
    return np.asarray(img)


@pytest.mark.parametrize("crop", [0.95, 1.0])
def test_augmentation_under_the_cap_is_bit_identical_to_before(crop):
    """Same draws from the same rng, same pixels, for every seed; above the cap the size is the same and
    the pixels move by one resample's difference."""
    cfg = AugmentConfig(crop_scale=crop)
    for seed in range(20):
        img = frame(60, 80, seed)
        old = old_augment_image(img, cfg, 100_000, np.random.default_rng(seed))
        aug = draw_augment(cfg, np.random.default_rng(seed))
        assert isinstance(aug, ImageAugment)
        np.testing.assert_array_equal(aug.apply(img, (60, 80)), old)
        big = frame(240, 320, seed)
        before = old_augment_image(big, cfg, 100 * 75, np.random.default_rng(seed))
        after = draw_augment(cfg, np.random.default_rng(seed)).apply(big, fit_max_pixels(240, 320, 100 * 75))
        assert after.shape == before.shape == (75, 100, 3)


def test_the_qwen_grid_is_transformers_smart_resize():
    """The size the Qwen-VL adapter resizes to is the image processor's own rule (written out once)."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize

    rng = np.random.default_rng(0)
    for _ in range(500):
        h, w = (int(x) for x in rng.integers(8, 700, 2))
        if max(h, w) / min(h, w) > 200:
            continue
        factor, lo, hi = (
            int(rng.choice([28, 32])),
            int(rng.integers(0, 5000)),
            int(rng.integers(4000, 200_000)),
        )
        assert grid_size(h, w, factor, lo, hi) == smart_resize(h, w, factor, lo, hi)
