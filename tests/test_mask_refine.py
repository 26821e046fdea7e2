"""The guided-filter mask refinement: the fast path against its slow twin, and what it does to
a blurred mask of a white disc on green (the student's prototype masks at 1/4 resolution)."""

import cv2
import numpy as np
import pytest

from flope.detect.mask_refine import (GuidedRefineConfig, guided_filter_rgb, guided_filter_rgb_reference,
                                      refine_mask_guided, refine_masks_guided)


def _dice(a, b):
    return 2.0 * (a & b).sum() / (a.sum() + b.sum())


def _scene(h=120, w=160, c=(70.0, 58.0), r=22.0, seed=0):
    """A white-pink disc on a textured green background; the true mask; a blocky mask as a YOLO
    prototype at 1/10 of the image would give it (an 8-px-blurred disc of the wrong radius)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    true = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= r ** 2
    img = np.empty((h, w, 3), np.float32)
    img[...] = (40, 110, 35)
    img += rng.normal(0, 8, img.shape)
    img[true] = (235, 215, 220) + rng.normal(0, 6, (int(true.sum()), 3))
    rgb = np.clip(img, 0, 255).astype(np.uint8)
    coarse = ((xx - c[0] - 3) ** 2 + (yy - c[1] + 2) ** 2 <= (r + 4) ** 2).astype(np.float32)
    coarse = cv2.resize(cv2.resize(coarse, (w // 10, h // 10), interpolation=cv2.INTER_AREA), (w, h),
                        interpolation=cv2.INTER_LINEAR) > 0.5
    return rgb, true, coarse


def test_fast_guided_filter_matches_the_reference():
    rgb, _, coarse = _scene(h=34, w=41)
    I = rgb.astype(np.float32) / 255
    p = coarse.astype(np.float32)
    for r, eps in [(2, 1e-4), (4, 1e-2)]:
        fast = guided_filter_rgb(I, p, r, eps)
        ref = guided_filter_rgb_reference(I, p, r, eps)
        assert np.abs(fast - ref).max() < 2e-3, (r, eps, np.abs(fast - ref).max())


def test_subsampled_filter_stays_close_to_the_full_one():
    rgb, _, coarse = _scene()
    I = rgb.astype(np.float32) / 255
    full = guided_filter_rgb(I, coarse.astype(np.float32), 8, 1e-4) > 0.5
    sub = guided_filter_rgb(I, coarse.astype(np.float32), 8, 1e-4, subsample=2) > 0.5
    assert _dice(full, sub) > 0.97


def test_refinement_snaps_a_blurred_mask_to_the_flower():
    for seed in range(3):
        rgb, true, coarse = _scene(seed=seed)
        refined = refine_mask_guided(rgb, coarse)
        assert _dice(coarse, true) < 0.9
        assert _dice(refined, true) > 0.97, _dice(refined, true)
        assert _dice(refined, true) > _dice(coarse, true) + 0.05


def test_refinement_of_several_instances_and_of_an_empty_mask():
    rgb, true, coarse = _scene()
    masks = np.stack([coarse, np.zeros_like(coarse)])
    ys, xs = np.nonzero(coarse)
    boxes = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], [0, 0, 5, 5]], np.float32)
    out = refine_masks_guided(rgb, masks, boxes)
    assert out.shape == masks.shape and out.dtype == bool
    assert _dice(out[0], true) > 0.97
    assert not out[1].any()
    with pytest.raises(ValueError, match="rgb must be"):
        refine_masks_guided(rgb[:10], masks)


def test_flat_image_only_smooths_the_mask():
    # no colour edge to follow: the filter is a smoothing of the mask (a convex mask shrinks a
    # little); it adds nothing outside it and keeps its centre
    _, _, coarse = _scene()
    flat = np.full(coarse.shape + (3,), 128, np.uint8)
    out = refine_mask_guided(flat, coarse, config=GuidedRefineConfig())
    assert out.any() and not (out & ~coarse).any()
    c0 = np.argwhere(coarse).mean(0)
    c1 = np.argwhere(out).mean(0)
    assert np.abs(c0 - c1).max() < 1.0
