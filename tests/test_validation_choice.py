"""The settings chosen on validation (clients/two_stage_settings.py): the default stays unless another
combination gets more poses right on enough frames to be told from chance (b - c >= max(2, 2 sqrt(b + c)))."""

from __future__ import annotations

import numpy as np

from clients.two_stage_settings import DEFAULT_SETTINGS, significantly_better


def _pair(b: int, c: int, same: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """(alt, base) over b + c + same frames: b where only alt is right, c where only base is, `same` both right."""
    alt = np.array([True] * b + [False] * c + [True] * same)
    base = np.array([False] * b + [True] * c + [True] * same)
    return alt, base


def test_the_default_is_the_dark_decoder_with_the_refine_pass():
    assert DEFAULT_SETTINGS == ("dark", True)


def test_a_few_frames_of_difference_do_not_change_the_settings():
    # the demo's measured case: 0.91 against 0.89 ADD on 100 validation frames is b - c = 2
    assert not significantly_better(*_pair(3, 1))  # 2 < 2 * sqrt(4) = 4
    assert not significantly_better(*_pair(3, 0))  # 3 < 2 * sqrt(3) = 3.46
    assert not significantly_better(*_pair(6, 1))  # 5 < 2 * sqrt(7) = 5.29


def test_a_clear_gain_changes_them():
    assert significantly_better(*_pair(4, 0))  # 4 >= 2 * sqrt(4) = 4
    assert significantly_better(*_pair(7, 1))  # 6 >= 2 * sqrt(8) = 5.66
    assert significantly_better(*_pair(9, 1))  # 8 >= 2 * sqrt(10) = 6.32


def test_worse_or_equal_never_changes_them():
    assert not significantly_better(*_pair(0, 5))
    assert not significantly_better(*_pair(0, 0))
