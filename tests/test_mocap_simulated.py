import math

import numpy as np

from formflight.interfaces.mocap.simulated import MN, generate_noise
from formflight.scenario import Mocap


def test_noise_statistics_and_seeding():
    cfg = Mocap(noise_m=0.001, noise_deg=0.1).config(200.0)
    n1, m1 = generate_noise(cfg, 20000, 2, np.random.default_rng(5))
    n2, m2 = generate_noise(cfg, 20000, 2, np.random.default_rng(5))
    n3, _ = generate_noise(cfg, 20000, 2, np.random.default_rng(6))
    assert np.array_equal(n1, n2) and np.array_equal(m1, m2) and not np.array_equal(n1, n3)
    assert math.isclose(n1[:, :, MN.span("P")].std(), 0.001, rel_tol=0.02)
    assert math.isclose(n1[:, :, MN.span("ROT")].std(), math.radians(0.1), rel_tol=0.02)


def test_dropout_bursts_have_the_configured_rate_and_length():
    cfg = Mocap(dropout_rate_per_s=0.5, dropout_mean_s=0.05).config(200.0)
    _, miss = generate_noise(cfg, 200 * 2000, 1, np.random.default_rng(1))
    m = miss[:, 0].astype(int)
    starts = np.sum(np.diff(m) == 1)
    frac = m.mean()
    assert math.isclose(starts / 2000.0, 0.5 * (1 - frac), rel_tol=0.15)  # bursts per second
    mean_len = frac * len(m) / starts / 200.0
    assert 0.04 < mean_len < 0.075  # exponential mean rounded up to whole frames


def test_no_dropouts_when_disabled():
    _, miss = generate_noise(Mocap(dropout_rate_per_s=0.0).config(200.0), 1000, 3, np.random.default_rng(0))
    assert miss.sum() == 0
