"""examples/bcnd_weights.py's pieces: the per-mode summary and the heading error."""

import numpy as np
from _scripts import load_script

bw = load_script("examples/bcnd_weights.py")


def test_heading_error_wraps_around_pi():
    th = np.array([3.1, -3.1, 0.2, 0.0])
    ref = np.array([-3.1, 3.1, -0.1, 0.0])
    a = np.stack([np.cos(th), np.sin(th)], 1) * np.array([[2.0], [0.5], [1.0], [3.0]])
    y = np.stack([np.cos(ref), np.sin(ref)], 1)
    np.testing.assert_allclose(
        bw.heading_error(a, y), [2 * np.pi - 6.2] * 2 + [0.3, 0.0], atol=1e-12
    )


def test_by_mode_means_each_modes_points_and_skips_an_absent_one():
    weights = np.array([[1.0, 1.0, 1.0, 1.0], [0.9, 0.7, 0.2, 0.4]])
    gamma = np.array([1.0, 0.8, -1.0, 0.0])
    gap = np.array([0.01, 0.03, 0.5, 0.1])
    mode = np.array([0, 0, 2, 2])
    out = bw.by_mode(weights, gamma, gap, mode, ["safe", "inexperienced", "aggressive"])
    assert list(out) == ["safe", "aggressive"]
    assert out["safe"] == {
        "points": 2,
        "weight": [1.0, 0.8],
        "leverage": 0.9,
        "heading_error": 0.02,
    }
    assert out["aggressive"]["weight"] == [1.0, 0.3] and out["aggressive"]["leverage"] == -0.5
    md = bw.table({"0/front": {"modes": out}})
    assert (
        md.count("\n") == 4 and "| 0 | front | aggressive | 2 | 1.00 / 0.30 | -0.50 | 0.300 |" in md
    )
