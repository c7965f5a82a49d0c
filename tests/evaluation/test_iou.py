"""Tests of the static / dynamic IoU against hand computations and a loop reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynmap.evaluation.iou import (
    IoUAccumulator,
    confusion_matrix,
    iou_dynamic,
    iou_mean,
    iou_static,
)


def test_hand_computed_example():
    labels = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2])
    probs = np.array([0.1, 0.2, 0.7, 0.5, 0.9, 0.6, 0.3, 0.99, 0.0], np.float32)
    # predicted (p > 0.5):  0,   0,   1,   0,   1,   1,   0,   -, -
    cm = confusion_matrix(labels, probs)
    assert cm.tolist() == [[3, 1], [1, 2]]  # [[TN, FP], [FN, TP]]
    assert iou_static(cm) == pytest.approx(3 / (3 + 1 + 1))
    assert iou_dynamic(cm) == pytest.approx(2 / (2 + 1 + 1))
    assert iou_mean(cm) == pytest.approx((3 / 5 + 2 / 4) / 2)
    classes = (probs > 0.5).astype(np.int64)
    assert np.array_equal(confusion_matrix(labels, classes), cm)
    assert np.array_equal(confusion_matrix(labels, classes.astype(bool)), cm)


def test_against_loop_reference_and_accumulation():
    rng = np.random.default_rng(0)
    acc = IoUAccumulator()
    total = np.zeros((2, 2), np.int64)
    for _ in range(5):
        labels = rng.integers(0, 3, size=(8, 16)).astype(np.uint8)
        probs = rng.random((8, 16)).astype(np.float32)
        ref = np.zeros((2, 2), np.int64)
        for lab, p in zip(labels.ravel(), probs.ravel(), strict=True):
            if lab != 2:
                ref[lab, int(p > 0.5)] += 1
        assert np.array_equal(acc.add(labels, probs), ref)
        total += ref
    assert np.array_equal(acc.confusion, total)
    tn, fp, fn, tp = total.ravel()
    assert acc.static == pytest.approx(tn / (tn + fp + fn))
    assert acc.dynamic == pytest.approx(tp / (tp + fp + fn))
    d = acc.as_dict()
    assert (d["tn"], d["fp"], d["fn"], d["tp"]) == (tn, fp, fn, tp)
    other = IoUAccumulator()
    other.merge(acc)
    assert np.array_equal(other.confusion, acc.confusion)


def test_undefined_classes_and_threshold():
    cm = confusion_matrix(np.zeros(4, np.uint8), np.zeros(4, np.float32))
    assert iou_static(cm) == 1.0 and math.isnan(iou_dynamic(cm)) and iou_mean(cm) == 1.0
    empty = confusion_matrix(np.full(3, 2), np.ones(3))
    assert empty.sum() == 0 and math.isnan(iou_mean(empty))
    # a tie at 0.5 is static, as the argmax of a two-class softmax
    assert confusion_matrix(np.array([1]), np.array([0.5])).tolist() == [[0, 0], [1, 0]]
    assert confusion_matrix(np.array([1]), np.array([0.5]), threshold=0.4).tolist() == [
        [0, 0], [0, 1]]


def test_input_errors():
    with pytest.raises(ValueError, match="shape"):
        confusion_matrix(np.zeros(3, np.uint8), np.zeros(4))
    with pytest.raises(ValueError, match="0, 1 or 2"):
        confusion_matrix(np.array([3]), np.array([0.1]))
    with pytest.raises(ValueError, match="NaN"):
        confusion_matrix(np.array([0]), np.array([np.nan]))
    with pytest.raises(ValueError, match="0 or 1"):
        confusion_matrix(np.array([0]), np.array([2]))
    with pytest.raises(ValueError, match="integer"):
        confusion_matrix(np.array([0.0]), np.array([0.2]))
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        iou_static(np.zeros((3, 3)))


def test_iou_arrays_match_the_scalar_functions():
    from dynmap.evaluation.iou import iou_arrays

    rng = np.random.default_rng(0)
    cms = rng.integers(0, 20, (3, 5, 2, 2))
    cms[0, 0] = 0                      # nothing at all: every IoU undefined
    cms[0, 1] = [[7, 0], [0, 0]]       # no dynamic point, none predicted: dynamic undefined
    got = iou_arrays(cms)
    for name, f in (("iou_static", iou_static), ("iou_dynamic", iou_dynamic),
                    ("iou_mean", iou_mean)):
        assert got[name].shape == (3, 5)
        ref = np.array([[f(cm) for cm in row] for row in cms])
        np.testing.assert_allclose(got[name], ref, rtol=1e-12, equal_nan=True)
    with pytest.raises(ValueError, match="2, 2"):
        iou_arrays(np.zeros((3, 4)))
