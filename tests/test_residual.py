import numpy as np
import pytest

from ipens_plugin.segmenters.residual import ResidualConfig, kernel_for_height, residual_binary, residual_labels


def _square_with_hole_and_speck() -> np.ndarray:
    mask = np.zeros((40, 40), dtype=np.uint8)
    mask[8:30, 8:30] = 1
    mask[18:20, 18:20] = 0  # a 2x2 hole inside the target
    mask[35, 35] = 1  # an isolated speck
    return mask


def test_binary_fills_hole_and_removes_speck():
    mask = _square_with_hole_and_speck()
    out = residual_binary(mask)
    assert out.dtype == bool and out.shape == mask.shape
    assert out[18:20, 18:20].all()
    assert not out[35, 35]
    # the target itself survives with its corners
    assert out[8:30, 8:30].all()
    assert out.sum() == 22 * 22


def test_binarises_any_positive_value():
    mask = _square_with_hole_and_speck().astype(np.float32) * 0.3
    assert residual_binary(mask)[18:20, 18:20].all()


def test_target_touching_the_border_is_kept():
    mask = np.zeros((20, 20), dtype=np.uint8)
    mask[:, :6] = 1
    assert residual_binary(mask)[:, :6].all()


def test_kernel_size_changes_what_counts_as_a_speck():
    mask = np.zeros((40, 40), dtype=np.uint8)
    mask[20:36, 20:36] = 1  # the target
    mask[5:11, 5:11] = 1  # 6x6 blob away from it: survives k=5, removed by k=7
    assert residual_binary(mask, kernel_size=5)[5:11, 5:11].sum() == 36
    assert residual_binary(mask, kernel_size=7)[5:11, 5:11].sum() == 0
    assert residual_binary(mask, kernel_size=7)[20:36, 20:36].all()
    with pytest.raises(ValueError):
        residual_binary(mask, kernel_size=0)


def test_multilabel_per_id_and_overlap_rule():
    labels = np.zeros((50, 50), dtype=np.uint16)
    labels[5:25, 5:25] = 2
    labels[14:16, 14:16] = 0  # hole in 2
    labels[30:45, 5:45] = 9
    labels[2, 45] = 9  # speck of 9, far from every target
    # a thin sliver of 5 cutting through 9: 9's closing bridges over it
    labels[30:45, 24:26] = 5
    out = residual_labels(labels)
    assert out.dtype == labels.dtype
    assert (out[14:16, 14:16] == 2).all()
    assert out[2, 45] == 0
    # 5 is thinner than the kernel, but it is an organ, not a speck: it keeps its pixels
    assert (out[30:45, 24:26] == 5).all()
    assert set(np.unique(out)) == {0, 2, 5, 9}


def test_multilabel_overlapping_claims_keep_their_original_owner():
    # 1 wraps around a tongue of 2; each id's closing alone claims part of the other's pixels
    labels = np.zeros((24, 24), dtype=np.uint16)
    labels[8:12, 18:24] = 1
    labels[15, 18:24] = 1
    labels[12:15, 15:24] = 2
    labels[15:23, 15:18] = 2
    labels[16:23, 18:21] = 2
    claims_1 = residual_binary(labels == 1)
    claims_2 = residual_binary(labels == 2)
    both = claims_1 & claims_2
    assert both.any() and set(np.unique(labels[both])) == {1, 2}
    out = residual_labels(labels)
    np.testing.assert_array_equal(out[both], labels[both])
    # swapping the two ids swaps the answer: the rule does not favour processing order
    swapped = np.choose(labels, [0, 2, 1]).astype(np.uint16)
    np.testing.assert_array_equal(residual_labels(swapped), np.choose(out, [0, 2, 1]))


@pytest.mark.parametrize("inner, outer", [(8, 3), (3, 8)])
def test_multilabel_background_claimed_by_two_goes_to_smallest_id(inner, outer):
    # a bar of `inner` flanked by two short bars of `outer` at the image corner: both
    # closings claim the background pixel (0, 0)
    labels = np.zeros((20, 20), dtype=np.uint16)
    labels[0:9, 1:3] = inner
    labels[1:5, 0] = outer
    labels[1:5, 3] = outer
    labels[3:6, 14:20] = outer
    both_bg = residual_binary(labels == inner) & residual_binary(labels == outer) & (labels == 0)
    assert both_bg.any()
    out = residual_labels(labels)
    assert (out[both_bg] == min(inner, outer)).all()


def test_config_switch_and_key():
    labels = np.zeros((20, 20), dtype=np.uint16)
    labels[10:18, 10:18] = 1
    labels[3, 3] = 1  # a speck of target 1
    assert ResidualConfig(enabled=False).apply(labels)[3, 3] == 1
    assert ResidualConfig(kernel_size=5).apply(labels)[3, 3] == 0
    assert ResidualConfig(kernel_size=5).cache_key() != ResidualConfig(kernel_size=3).cache_key()
    assert ResidualConfig().cache_key() != ResidualConfig(kernel_size=5).cache_key()
    assert ResidualConfig(enabled=False).cache_key() != ResidualConfig().cache_key()
    assert set(ResidualConfig().apply_all({0: labels, 4: labels})) == {0, 4}


def test_default_kernel_follows_image_height():
    assert ResidualConfig().for_height(720).kernel_size == 5
    assert ResidualConfig().for_height(240).kernel_size == kernel_for_height(240) == 1
    assert ResidualConfig(kernel_size=7).for_height(240).kernel_size == 7
    speck = np.zeros((720, 40), dtype=np.uint16)
    speck[150:200, 5:35] = 1  # the target
    speck[100:103, 10:13] = 1  # and a speck of it
    assert not ResidualConfig().apply(speck)[100:103].any()
    assert ResidualConfig().apply(speck[:240])[100:103].any()


def test_kernel_scales_with_image_height_and_keeps_thin_organs():
    assert kernel_for_height(720) == 5
    assert kernel_for_height(1080) == 7
    assert kernel_for_height(240) == 1
    stem = np.zeros((240, 320), dtype=np.uint8)
    stem[20:220, 150:152] = 1
    assert residual_binary(stem, kernel_for_height(240)).sum() == stem.sum()


def test_organs_thinner_than_the_kernel_are_kept_specks_are_not():
    """A plain 3x3 opening erases a 2-px stem and every 1-2 px grain; by reconstruction they stay whole,
    and so does a thin part of an organ attached to a part the opening keeps."""
    stem = np.zeros((240, 320), dtype=np.uint8)
    stem[20:220, 150:152] = 1
    speck = stem.copy()
    speck[10, 10] = 1
    kept = residual_binary(speck, 5)
    assert kept[20:220, 150:152].all() and not kept[10, 10]
    grain = np.zeros((40, 40), dtype=np.uint8)
    grain[20:22, 20] = 1
    assert residual_binary(grain, 3).sum() == 2
    leaf = np.zeros((60, 60), dtype=np.uint8)
    leaf[10:30, 10:30] = 1
    leaf[30:50, 19:21] = 1  # a 2-px tip on the blade
    assert residual_binary(leaf, 5)[30:50, 19:21].all()


def test_every_piece_of_a_stem_crossed_by_a_leaf_is_kept():
    """A 2-px stem that a leaf in front cuts into three pieces: each piece is larger than the kernel, though
    thinner, so it stays (an opening by reconstruction kept only the largest); a 2x2 speck still goes."""
    stem = np.zeros((240, 320), dtype=np.uint8)
    for top, bottom in ((20, 80), (90, 150), (160, 220)):
        stem[top:bottom, 150:152] = 1
    stem[5:7, 5:7] = 1
    kept = residual_binary(stem, 3)
    assert kept[20:220, 150:152].sum() == stem[20:220, 150:152].sum()
    assert not kept[5:7, 5:7].any()
