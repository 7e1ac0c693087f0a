"""The recipe's functions: LDS weights against a DIR-style reference built here from scipy, and LDS in the loss."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.ndimage import convolve1d, gaussian_filter1d

from dqi.training.recipe import lds_kernel, lds_weights
from dqi.training.train import Trainer
from tests.helpers import tiny_config, write_toy_labels


def _dir_weights(targets, kernel_size=5, sigma=2.0, max_target=101) -> np.ndarray:
    """What the DIR code (and the authors' release, `_weights_generation`) computes, step by step with scipy."""
    impulse = [0.0] * (kernel_size // 2) + [1.0] + [0.0] * (kernel_size // 2)
    window = gaussian_filter1d(impulse, sigma=sigma) / max(gaussian_filter1d(impulse, sigma=sigma))
    counts = {bin_: 0 for bin_ in range(max_target)}
    for target in targets:
        counts[min(max_target - 1, int(target))] += 1
    smoothed = convolve1d(np.asarray([np.sqrt(counts[b]) for b in range(max_target)]), weights=window,
                          mode="constant")
    weights = np.array([1.0 / smoothed[min(max_target - 1, int(target))] for target in targets])
    return weights * len(weights) / weights.sum()


@pytest.mark.parametrize("kernel_size, sigma", [(5, 2.0), (3, 1.0), (7, 3.0), (5, 1.0), (9, 2.0), (1, 2.0), (21, 7.3)])
def test_kernel_is_gaussian_filter1d_of_an_impulse(kernel_size, sigma):
    impulse = np.zeros(kernel_size)
    impulse[kernel_size // 2] = 1.0
    expected = gaussian_filter1d(impulse, sigma)
    np.testing.assert_allclose(lds_kernel(kernel_size, sigma), expected / expected.max(), rtol=1e-12, atol=1e-15)


def test_the_released_window_is_not_the_exact_gaussian():
    # DIR's filter reflects the impulse at the ends of its 5 samples: flatter than exp(-x^2 / 8).
    np.testing.assert_allclose(lds_kernel(5, 2.0), [0.8583, 0.9458, 1.0, 0.9458, 0.8583], atol=5e-5)
    assert lds_kernel(5, 2.0)[0] > np.exp(-4 / 8) + 0.25  # 0.858 against 0.607


@pytest.mark.parametrize("case", ["many bins", "two bins", "one bin", "ends", "above 100 and below 0", "few bins"])
def test_weights_equal_the_dir_reference(case):
    rng = np.random.default_rng(0)
    targets, max_target = {
        "many bins": (np.concatenate([rng.normal(55, 12, 3000), rng.uniform(0, 100, 200)]).clip(0, 100), 101),
        "two bins": (np.array([40.2, 40.9, 41.5, 41.1, 40.0, 41.99, 40.5]), 101),  # fewer than 5 bins occupied
        "one bin": (np.array([63.2, 63.7, 63.9]), 101),
        "ends": (np.array([0.0, 0.3, 1.2, 99.5, 100.0, 100.0, 50.0]), 101),  # windows cut by the padding
        "above 100 and below 0": (np.array([-0.5, 3.0, 120.0, 100.2, 99.9, 47.0]), 101),
        "few bins": (np.array([0.1, 1.5, 2.7, 2.2, 1.0]), 3),  # 3 bins in all, fewer than the 5-bin window
    }[case]
    reference_targets = np.maximum(targets, 0.0)  # int(-0.5) is 0 in DIR too; below -1 DIR has no bin at all
    weights = lds_weights(targets, kernel_size=5, sigma=2.0, max_target=max_target)
    assert weights.dtype == np.float32 and weights.shape == targets.shape
    np.testing.assert_allclose(weights, _dir_weights(reference_targets, max_target=max_target), rtol=1e-6)
    assert weights.mean() == pytest.approx(1.0, rel=1e-6)


def test_weights_shift_nothing_when_few_bins_are_occupied():
    # Frames in two neighbouring bins, 4 and 3 of them: the smoothed values of the two bins are
    # 2 + 0.946 sqrt(3) and sqrt(3) + 0.946 * 2, so the weights are near 1, not shifted by a short window.
    weights = lds_weights(np.array([40.2, 40.9, 40.5, 40.0, 41.5, 41.1, 41.99]))
    a, b = 2 + lds_kernel()[1] * np.sqrt(3), np.sqrt(3) + lds_kernel()[1] * 2
    expected = np.array([1 / a] * 4 + [1 / b] * 3)
    np.testing.assert_allclose(weights, expected * 7 / expected.sum(), rtol=1e-6)
    assert np.abs(weights - 1).max() < 0.05


def test_equal_targets_weigh_one_and_rare_ones_more():
    np.testing.assert_array_equal(lds_weights(np.full(9, 63.2)), np.ones(9, np.float32))
    weights = lds_weights(np.array([50.1, 50.4, 50.7, 51.2, 50.9, 50.3, 90.0]))
    assert weights[-1] > 2 * weights[:-1].max()  # the lone 90 weighs more than the crowd around 50


@pytest.fixture(scope="module")
def toy_labels(tmp_path_factory) -> Path:
    return write_toy_labels(tmp_path_factory.mktemp("toy"), n=40)


def test_lds_weights_change_the_loss_of_a_batch(toy_labels, tmp_path):
    with Trainer(tiny_config(toy_labels, tmp_path / "plain", loss="mse")) as plain, \
            Trainer(tiny_config(toy_labels, tmp_path / "lds", loss="mse", lds=True)) as smoothed:
        np.testing.assert_array_equal(smoothed.weights.numpy(), lds_weights(smoothed.train_set.targets))
        assert torch.equal(plain.weights, torch.ones(len(plain.train_set)))
        batch = plain._to_device(next(iter(plain.train_loader)))  # the same seed: the same frames and weights
        assert torch.equal(batch["index"], next(iter(smoothed.train_loader))["index"])
        for trainer in (plain, smoothed):
            trainer.network.eval()
        with torch.no_grad():
            per_frame = smoothed._loss(smoothed.network(batch), batch["target"])
            unweighted, weighted = plain._batch_loss(batch), smoothed._batch_loss(batch)
        torch.testing.assert_close(unweighted, per_frame.mean())
        torch.testing.assert_close(weighted, (per_frame * smoothed.weights[batch["index"]]).mean())
        assert abs(float(weighted) - float(unweighted)) > 0.05 * float(unweighted), (weighted, unweighted)


def test_lds_on_equal_targets_is_the_plain_loss(toy_labels, tmp_path):
    table = pd.read_parquet(toy_labels)
    table["dqi"] = 57.5 + 1e-6 * np.arange(len(table))  # one LDS bin (a constant target is refused)
    table.to_parquet(tmp_path / "flat.parquet")
    with Trainer(tiny_config(tmp_path / "flat.parquet", tmp_path / "lds", lds=True)) as trainer:
        assert torch.equal(trainer.weights, torch.ones(len(trainer.train_set)))
