"""Sample construction against hand-computed chunks; Gaussian normalization + padding; seeded augmentation."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.data.images import AugmentConfig, augment_image
from ervla.data.normalize import Normalizer
from ervla.data.samples import (
    DeltaConfig,
    SampleConfig,
    action_chunk,
    normalize_targets,
    sample_stats,
    valid_frames,
)

ACT = np.arange(5 * 2, dtype=np.float32).reshape(5, 2)  # a_t = [2t, 2t + 1]
STATE = np.zeros((5, 2), dtype=np.float32)


def test_pad_truncation_masks_the_missing_steps():
    chunk, mask = action_chunk(ACT, STATE, 3, SampleConfig(horizon=4))
    np.testing.assert_array_equal(chunk, [[6, 7], [8, 9], [0, 0], [0, 0]])
    np.testing.assert_array_equal(mask, [True, True, False, False])


def test_repeat_truncation_holds_the_last_action():
    chunk, mask = action_chunk(ACT, STATE, 3, SampleConfig(horizon=4, truncation="repeat"))
    np.testing.assert_array_equal(chunk, [[6, 7], [8, 9], [8, 9], [8, 9]])
    assert mask.all()


def test_ideal_length_keeps_only_full_chunks():
    cfg = SampleConfig(horizon=4, use_ideal_length=True)
    np.testing.assert_array_equal(valid_frames(5, cfg), [0, 1])
    np.testing.assert_array_equal(valid_frames(5, SampleConfig(horizon=4)), [0, 1, 2, 3, 4])
    assert len(valid_frames(3, cfg)) == 0
    with pytest.raises(ValueError, match="use_ideal_length"):
        action_chunk(ACT, STATE, 2, cfg)


def test_delta_actions_wrap_euler_angles():
    # absolute targets [x, yaw]; the state yaw is +3.1 rad, targets cross the +-pi seam
    acts = np.array([[1.0, 3.12], [1.5, -3.13], [2.0, -3.0]], dtype=np.float32)
    states = np.array([[0.5, 3.1], [0, 0], [0, 0]], dtype=np.float32)
    cfg = SampleConfig(horizon=3, delta=DeltaConfig(action_dims=(0, 1), state_dims=(0, 1), wrap_dims=(1,)))
    chunk, _ = action_chunk(acts, states, 0, cfg)
    two_pi = 2 * np.pi
    expected = [[0.5, 3.12 - 3.1], [1.0, -3.13 - 3.1 + two_pi], [1.5, -3.0 - 3.1 + two_pi]]
    np.testing.assert_allclose(chunk, expected, atol=1e-5)
    assert np.all(np.abs(chunk[:, 1]) < 0.3)  # no 2 pi jumps
    unwrapped, _ = action_chunk(acts, states, 0, SampleConfig(horizon=3, delta=DeltaConfig((1,), (1,))))
    assert unwrapped[1, 1] < -6  # without wrapping the delta jumps by ~2 pi
    with pytest.raises(ValueError, match="same length"):
        DeltaConfig(action_dims=(0, 1), state_dims=(0,))


def test_normalized_padded_targets_and_stats_of_the_transformed_chunks():
    cfg = SampleConfig(horizon=4)
    stats = sample_stats([(ACT, STATE + np.arange(5)[:, None])], cfg)
    out = normalize_targets(Normalizer(stats), STATE[3], *action_chunk(ACT, STATE, 3, cfg), width=60)
    assert out["actions"].shape == (4, 60) and out["state"].shape == (60,)
    m = out["action_mask"]
    assert m[:2, :2].all() and not m[2:].any() and not m[:, 2:].any()
    mean, std = stats["action"].mean, stats["action"].std
    np.testing.assert_allclose(out["actions"][0, :2], (ACT[3] - mean) / std, rtol=1e-5)
    assert np.all(out["actions"][2:] == 0) and np.all(out["actions"][:, 2:] == 0)
    # chunks of frames 0..4 hold steps 0..3, 1..4, 2..4, 3..4, 4: the loss sees step 4 five times
    seen = np.concatenate([ACT[t : t + 4] for t in range(5)])
    np.testing.assert_allclose(mean, seen.mean(0), rtol=1e-6)


def test_target_clip_bounds_only_the_outlying_normalized_actions():
    # one step 100 units away from the rest: its z-score is far above 3, the others stay inside
    acts = np.zeros((20, 2), dtype=np.float32)
    acts[10, 0] = 100.0
    acts[:, 1] = np.linspace(-1, 1, 20)
    cfg = SampleConfig(horizon=4, target_clip=3.0)
    norm = Normalizer(sample_stats([(acts, np.zeros((20, 2), np.float32))], cfg))
    plain = normalize_targets(norm, STATE[0], *action_chunk(acts, np.zeros((20, 2)), 8, cfg), width=4)
    clipped = normalize_targets(
        norm, STATE[0], *action_chunk(acts, np.zeros((20, 2)), 8, cfg), width=4, clip=3.0
    )
    assert plain["actions"][2, 0] > 3.0  # the outlier, without the clip
    assert clipped["actions"][2, 0] == pytest.approx(3.0)
    keep = np.abs(plain["actions"]) <= 3.0
    np.testing.assert_array_equal(clipped["actions"][keep], plain["actions"][keep])  # the rest untouched
    np.testing.assert_array_equal(clipped["action_mask"], plain["action_mask"])
    for bad in (-1.0, 0.5):
        with pytest.raises(ValueError, match=r"sample\.target_clip"):
            SampleConfig(target_clip=bad)


def test_build_sample_applies_the_configured_target_clip():
    from ervla.data.samples import build_sample

    acts = np.zeros((20, 2), dtype=np.float32)
    acts[10, 0] = 100.0
    acts[:, 1] = np.linspace(-1, 1, 20)
    states = np.zeros((20, 2), np.float32)
    frame = {"images": {}, "instruction": "x", "frame": 8}
    for clip in (0.0, 3.0):
        cfg = SampleConfig(horizon=4, width=4, target_clip=clip)
        norm = Normalizer(sample_stats([(acts, states)], cfg))
        out = build_sample(frame, acts, states, norm, cfg, None, train=False)
        peak = float(out["actions"][2, 0])
        assert (peak == pytest.approx(3.0)) if clip else (peak > 3.0)


def test_augmentation_is_seeded_and_shape_preserving():
    from ervla.data.images import fit_max_pixels

    img = np.random.default_rng(0).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    cfg = AugmentConfig()
    a = augment_image(img, cfg, np.random.default_rng(1))
    b = augment_image(img, cfg, np.random.default_rng(1))
    c = augment_image(img, cfg, np.random.default_rng(2))
    assert a.shape == img.shape and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, img)
    size = fit_max_pixels(60, 80, 1200)  # the model's size, given: augmentation resizes to it in its crop
    small = augment_image(img, cfg, np.random.default_rng(1), size=size)
    assert small.shape[:2] == size and size[0] * size[1] <= 1200 and abs(size[1] / size[0] - 80 / 60) < 0.1
    eval_img = augment_image(img, AugmentConfig(enabled=False), np.random.default_rng(1))
    np.testing.assert_array_equal(eval_img, img)
    with pytest.raises(ValueError, match="crop_scale"):
        AugmentConfig(crop_scale=0.0)


def test_a_sample_config_without_a_horizon_is_refused_where_it_builds_chunks():
    """The horizon is the model's (TrainConfig.sample_config fills it); a SampleConfig built without a model
    and without horizon= is a named error, not a default chunk length (it was 10, silently)."""
    from ervla.data.samples import SampleConfig, valid_frames

    with pytest.raises(ValueError, match=r"sample\.horizon is unset.*model\.backbone\.action_horizon"):
        valid_frames(20, SampleConfig())
    assert len(valid_frames(20, SampleConfig(horizon=5, use_ideal_length=True))) == 16
