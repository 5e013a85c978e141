"""Domain-randomised detector augmentation: masks follow the geometry, only the background is replaced."""
import numpy as np
import pytest

from pipeline.detector.augment import DetectorAugConfig, augment_sample

OFF = DetectorAugConfig(scale_prob=0.0, colour_prob=0.0, background_prob=0.0, hue_prob=0.0, grayscale_prob=0.0,
                        camera_prob=0.0)


def _scene(h=96, w=128):
    rgb = np.full((h, w, 3), 90, np.uint8)
    masks = np.zeros((2, h, w), bool)
    masks[0, 20:50, 30:60] = True           # a red object
    masks[1, 60:80, 90:110] = True          # a green one
    rgb[masks[0]] = (230, 20, 20)
    rgb[masks[1]] = (20, 230, 20)
    distractor = np.zeros((h, w), bool)
    distractor[5:15, 5:15] = True           # neither background nor a target
    rgb[distractor] = (20, 20, 230)
    return rgb, masks, [1, 6], ~(masks.any(0) | distractor)


def test_zoom_moves_masks_with_the_pixels():
    rgb, masks, labels, background = _scene()
    for seed in range(6):
        cfg = DetectorAugConfig(**{**OFF.__dict__, "scale_prob": 1.0, "scale_range": (0.7, 1.4)})
        out, m, l = augment_sample(rgb, masks, labels, background, np.random.default_rng(seed), cfg)
        assert out.shape == rgb.shape and m.shape[1:] == rgb.shape[:2] and len(m) == len(l)
        for mask, label in zip(m, l):
            colour = out[mask].mean(0)
            expected = (230, 20, 20) if label == 1 else (20, 230, 20)
            assert np.abs(colour - expected).max() < 25, (seed, label, colour)
    # Zoomed far out, the small objects fall under min_pixels and are dropped with their labels.
    tiny = DetectorAugConfig(**{**OFF.__dict__, "scale_prob": 1.0, "scale_range": (0.05, 0.05)})
    out, m, l = augment_sample(rgb, masks, labels, background, np.random.default_rng(0), tiny)
    assert len(m) == 0 and l == []


def test_background_replacement_leaves_objects_and_distractors_alone():
    rgb, masks, labels, background = _scene()
    cfg = DetectorAugConfig(**{**OFF.__dict__, "background_prob": 1.0})
    out, m, l = augment_sample(rgb, masks, labels, background, np.random.default_rng(3), cfg)
    assert np.array_equal(out[~background], rgb[~background]) and np.array_equal(m, masks) and l == labels
    assert (out[background] != 90).any()


def test_full_augmentation_is_deterministic_per_seed_and_keeps_shapes():
    rgb, masks, labels, background = _scene()
    a = augment_sample(rgb, masks, labels, background, np.random.default_rng(7))
    b = augment_sample(rgb, masks, labels, background, np.random.default_rng(7))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert a[0].dtype == np.uint8 and a[0].shape == rgb.shape
    gray = DetectorAugConfig(**{**OFF.__dict__, "grayscale_prob": 1.0})
    g, _, _ = augment_sample(rgb, masks, labels, background, np.random.default_rng(0), gray)
    assert np.array_equal(g[..., 0], g[..., 1]) and np.array_equal(g[..., 1], g[..., 2])


def test_training_rejects_an_unknown_augmentation(tmp_path):
    from pipeline.detector.train import DetectorTrainConfig as TrainConfig, train_detector

    with pytest.raises(ValueError, match="--augment must be"):
        train_detector(TrainConfig(data=str(tmp_path), out=str(tmp_path / "o"), augment="heavy"))
