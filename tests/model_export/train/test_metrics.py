"""The thesis's metrics and loss terms against hand-computed cases."""

import math

import numpy as np
import pytest
import torch

from model_export import metrics as mx
from model_export.losses import (
    best_point_mask,
    com_offset_loss,
    quality_loss,
    robust_sq,
    sample_spread_loss,
    sample_to_label_mse,
    sampling_loss,
    simplification_loss,
    top_m_loss,
)

# Five points on a line, 1 cm apart; quality peaks at x = 0.02.
LINE = np.array([[0.00, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [0.04, 0, 0]])
QUALITY = np.array([0.0, 0.6, 0.9, 0.4, 0.0])
LABELS = QUALITY >= 0.5


def test_classification_counts_and_ratios():
    pred = np.array([1, 1, 0, 0, 1, 0], bool)
    true = np.array([1, 0, 1, 0, 1, 0], bool)
    c = mx.ClassificationCounts.from_predictions(pred, true)
    assert (c.tp, c.fp, c.fn, c.tn) == (2, 1, 1, 2)
    assert c.accuracy == pytest.approx(4 / 6)
    assert c.precision == pytest.approx(2 / 3) and c.recall == pytest.approx(2 / 3)
    assert c.f1 == pytest.approx(2 / 3)
    assert mx.ClassificationCounts().f1 == 0.0  # no positives predicted or present


def test_top_k_distance_is_the_closest_of_the_first_k():
    ranked = np.array([4, 1, 2, 0, 3])
    assert mx.top_k_distance(LINE, ranked, QUALITY, 1) == pytest.approx(0.02)
    assert mx.top_k_distance(LINE, ranked, QUALITY, 3) == pytest.approx(0.0)


def test_best_point_ties_all_count():
    assert mx.best_point_mask(np.array([0.2, 1.0, 1.0])).tolist() == [False, True, True]
    assert not mx.best_point_mask(np.zeros(3)).any()


def test_coverage_unique_and_mae():
    samples = np.array([0, 0, 4, 2])  # positives are points 1 and 2
    # distances to nearest positive: 1, 1, 2, 0 cm -> within 2.5 cm: all four
    assert mx.coverage(LINE, samples, LABELS) == 1.0
    assert mx.coverage(LINE, samples, LABELS, radius_m=0.015) == pytest.approx(3 / 4)
    assert mx.unique_fraction(samples) == pytest.approx(3 / 4)
    assert mx.sample_mae_m(LINE, samples, LABELS) == pytest.approx(0.01)
    assert math.isnan(mx.coverage(LINE, samples, np.zeros(5, bool)))


def test_first_unique_keeps_order_and_rank_by_score_dedupes():
    assert mx.first_unique(np.array([3, 1, 3, 2, 1])).tolist() == [3, 1, 2]
    assert mx.first_unique(np.array([3, 1, 3, 2, 1]), 2).tolist() == [3, 1]
    ranked = mx.rank_by_score(np.array([0, 2, 0, 3]), np.array([0.1, 0.9, 0.8, 0.5]))
    assert ranked.tolist() == [2, 0, 3]


def test_pick_success_counts_distinct_attempts():
    assert mx.pick_success(np.array([0, 4, 1]), LABELS, 1) == 0.0
    assert mx.pick_success(np.array([0, 4, 1]), LABELS, 3) == 1.0
    assert mx.pick_success(np.array([0, 0, 0, 1]), LABELS, 2) == 1.0  # repeats skipped


def test_precision_recall_curve_and_average_precision():
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    labels = np.array([1, 0, 1, 0], bool)
    precision, recall, ap = mx.precision_recall_curve(scores, labels)
    np.testing.assert_allclose(precision, [1.0, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(recall, [0.5, 0.5, 1.0, 1.0])
    assert ap == pytest.approx(0.5 * 1.0 + 0.5 * 2 / 3)


def test_sampling_loss_is_zero_for_distinct_one_hot_rows_and_grows_with_repeats():
    distinct = torch.zeros(1, 2, 4)
    distinct[0, 0, 1] = distinct[0, 1, 3] = 1.0
    assert float(sampling_loss(distinct)) == 0.0
    repeated = torch.zeros(1, 2, 4)
    repeated[0, :, 1] = 1.0  # column sum 2: | |2 - .5| - .5 | = 1, averaged over 4 columns
    assert float(sampling_loss(repeated)) == pytest.approx(0.25)
    half = torch.full((1, 1, 2), 0.5)  # column sums 0.5: | 0 - .5 | = .5 each
    assert float(sampling_loss(half)) == pytest.approx(0.5)


def test_robust_sq_is_half_the_scaled_mse_near_zero_and_linear_far_away():
    s = 0.02
    near = robust_sq(torch.tensor(1e-6), s)
    assert float(near) == pytest.approx(0.5 * 1e-6 / s**2, rel=1e-3)
    far = robust_sq(torch.tensor(1.0), s)  # 1 m away
    assert float(far) == pytest.approx(math.sqrt(1 + 1 / s**2) - 1)


def test_simplification_loss_hand_computed():
    generated = torch.tensor([[[0.0, 0, 0], [0.03, 0, 0]]])
    reference = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [0.05, 0, 0]]])
    mask = torch.tensor([[True, True, False]])  # 0.05 is not a reference point
    s = 0.01
    rho = lambda d: math.sqrt(1 + (d / s) ** 2) - 1  # noqa: E731
    # reference -> nearest generated: 0, 1 cm; generated -> nearest reference: 0, 2 cm
    want = (rho(0) + rho(0.01)) / 2 + (rho(0) + rho(0.02)) / 2 + rho(0.02)
    got = simplification_loss(generated, reference, mask, s)
    assert float(got) == pytest.approx(want, rel=1e-4)


def test_sample_mse_skips_scenes_without_positives():
    xyz = torch.tensor(LINE, dtype=torch.float32).unsqueeze(0).repeat(2, 1, 1)
    positives = torch.tensor([LABELS.tolist(), [False] * 5])
    samples = xyz[:, [0]]
    got = sample_to_label_mse(samples, xyz, positives, 0.01)
    assert float(got) == pytest.approx(math.sqrt(2) - 1, rel=1e-4)  # scene 0 only, d = 1 cm


def test_sample_spread_penalises_samples_crowded_on_one_grasp_point():
    # Positives at x = 1 and 2 cm (LABELS); eq. 6.9 is 0 for both choices below, the
    # spread term only when every positive has a sample on it.
    xyz = torch.tensor(LINE, dtype=torch.float32).unsqueeze(0)
    positives = torch.tensor([LABELS.tolist()])
    crowded, spread = xyz[:, [1, 1]], xyz[:, [1, 2]]
    s = 0.01
    for samples in (crowded, spread):
        assert float(sample_to_label_mse(samples, xyz, positives, s)) == pytest.approx(0.0)
    want = (0.0 + (math.sqrt(2) - 1)) / 2  # positive at 2 cm is 1 cm from its nearest sample
    assert float(sample_spread_loss(crowded, xyz, positives, s)) == pytest.approx(want, rel=1e-4)
    assert float(sample_spread_loss(spread, xyz, positives, s)) == pytest.approx(0.0, abs=1e-6)
    none = torch.zeros_like(positives)
    assert float(sample_spread_loss(crowded, xyz, none, s)) == 0.0


def test_com_offset_loss_by_hand_and_only_where_the_centre_is_known():
    predicted = torch.tensor([[[0.5, 0.0, 0.0], [9.0, 9.0, 9.0], [0.0, 0.0, 0.02]]])
    target_m = torch.tensor([[[0.05, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, False, True]])
    # In units of 0.1 m: point 0 exact; point 2 off by 0.02 < beta = 0.1, so
    # 0.5 * 0.02^2 / 0.1; point 1 is masked out.
    want = (0.0 + 0.5 * 0.02**2 / 0.1) / 2
    assert float(com_offset_loss(predicted, target_m, mask)) == pytest.approx(want, rel=1e-4)
    # Linear beyond beta: 1 unit off gives 1 - beta / 2.
    far = torch.tensor([[[1.5, 0.0, 0.0]]])
    assert float(com_offset_loss(far, target_m[:, :1], mask[:, :1])) == pytest.approx(0.95)
    none = torch.zeros_like(mask)
    assert float(com_offset_loss(predicted, target_m, none)) == 0.0


def test_top_m_loss_falls_when_the_best_point_is_ranked_first():
    xyz = torch.tensor(LINE, dtype=torch.float32).unsqueeze(0)
    best = best_point_mask(torch.tensor(QUALITY, dtype=torch.float32).unsqueeze(0))
    assert best.tolist() == [[False, False, True, False, False]]
    good = torch.tensor([[[0.0, 0], [0, 0], [0, 5], [0, 0], [0, 0]]])
    bad = torch.tensor([[[0.0, 5], [0, 0], [0, 0], [0, 0], [0, 0]]])
    assert float(top_m_loss(good, xyz, best, 1, 0.01)) == pytest.approx(0.0, abs=1e-6)
    assert float(top_m_loss(bad, xyz, best, 1, 0.01)) > 0.9


def test_quality_loss_is_the_soft_target_cross_entropy_of_the_logit_margin():
    # Margins 0 and ln 3 give positive probabilities 1/2 and 3/4.
    logits = torch.tensor([[[0.0, 0.0], [0.0, math.log(3.0)]]])
    quality = torch.tensor([[0.2, 1.0]])
    expected = -(0.2 * math.log(0.5) + 0.8 * math.log(0.5) + math.log(0.75)) / 2
    assert quality_loss(logits, quality).item() == pytest.approx(expected, rel=1e-6)
    # Its minimum over the margin lies where the probability equals the quality.
    margins = torch.linspace(-4, 4, 801)
    values = [quality_loss(torch.tensor([[[0.0, float(m)]]]), torch.tensor([[0.3]])).item()
              for m in margins]
    best = float(torch.sigmoid(margins[int(np.argmin(values))]))
    assert best == pytest.approx(0.3, abs=0.01)


def test_best_f1_is_the_largest_f1_over_the_curve():
    precision = np.array([1.0, 0.5, 0.4])
    recall = np.array([0.25, 0.5, 1.0])
    # F1: 0.4, 0.5, 0.571...
    assert mx.best_f1(precision, recall) == pytest.approx(2 * 0.4 / 1.4)
    assert mx.best_f1(np.zeros(2), np.zeros(2)) == 0.0
