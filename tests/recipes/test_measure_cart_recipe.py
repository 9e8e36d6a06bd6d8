"""recipes/studies/measure_cart_sac_sides.py's start-distribution measurement against the reset's formula."""

from __future__ import annotations

import pytest
from recipe_loader import load_recipe


def test_the_reset_clamps_43_percent_of_the_starts_3_cm_from_the_right_obstacle():
    """The start is drawn in [x_left + 3, x_right] and clamped to x_right - 3 (docs/envs/cart_stem_contact.md, "Reset
    distribution"): the clamped share is E[3 / (x_right - x_left - 3)] = E[3 / (9 - 2 (U1 + U2))] = 0.435, and the
    cart starts on average 1.7 cm nearer the right obstacle than the left one (5.85 against 4.15 cm)."""
    result = load_recipe("studies/measure_cart_sac_sides.py").start_distribution(20_000)
    assert result["share_at_right_clamp"] == pytest.approx(0.435, abs=0.015)
    assert result["mean_distance_to_left_cm"] == pytest.approx(5.85, abs=0.05)
    assert result["mean_distance_to_right_cm"] == pytest.approx(4.15, abs=0.05)
