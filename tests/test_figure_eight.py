"""towkite.verify.figure_eight: the lost figure-eight on constructed heading traces, with known answers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from towkite.verify.figure_eight import FigureEightRule, figure_eight_summary, psi_excursions

RULE = FigureEightRule(window_s=30.0, min_span_rad=4.2, max_winding_rad=7.0)
T = np.arange(0.0, 70.0, 0.1)


def table(*traces: np.ndarray) -> pd.DataFrame:
    """A campaign table of runs 0, 1, … with the ψ traces given [rad] on :data:`T`."""
    return pd.concat([pd.DataFrame({"run": run, "t": T, "psi": psi}) for run, psi in enumerate(traces)],
                     ignore_index=True)


def figure(amplitude: float = 2.5, period_s: float = 8.0, offset: float = 0.3) -> np.ndarray:
    """ψ of a figure-eight: a swing of ``amplitude`` each way about ``offset`` [rad]."""
    return offset + amplitude * np.sin(2 * np.pi * T / period_s)


def test_span_and_winding_of_known_traces():
    exc = psi_excursions(table(figure(), 0.5 * T, np.full_like(T, -0.3)), 30.0)
    assert exc.loc[0, "span_rad"] == pytest.approx(5.0, abs=1e-3)  # 2 × 2.5, the peaks fall on the grid
    assert exc.loc[0, "winding_rad"] == pytest.approx(2.5, abs=1e-3)
    assert exc.loc[1, "span_rad"] == pytest.approx(0.5 * 29.9) and exc.loc[1, "winding_rad"] == pytest.approx(14.95)
    assert exc.loc[2, "span_rad"] == 0.0 and exc.loc[2, "winding_rad"] == 0.0


def test_a_figure_eight_is_kept_and_both_losses_are_found():
    never_turns = figure(amplitude=1.5)           # spans 3 rad < 4.2
    loops = 0.4 * T + figure(amplitude=0.5)       # about 12 rad from its start within 30 s
    summary = figure_eight_summary(table(figure(), never_turns, loops, figure(amplitude=2.2)), RULE)
    assert summary["runs"] == 4 and summary["lost"] == 2 and summary["lost_runs"] == [1, 2]
    assert summary["no_figure"] == 1 and summary["looping"] == 1
    assert summary["min_span_rad"] == pytest.approx(3.0, abs=1e-3)
    assert summary["max_winding_rad"] > 7.0


def test_only_the_window_counts():
    late_loop = np.where(T < 30.0, figure(), figure()[T < 30.0][-1] + 0.5 * (T - 30.0))  # loops from 30 s on
    stalls_late = np.where(T < 30.0, figure(), 0.0)
    summary = figure_eight_summary(table(late_loop, stalls_late), RULE)
    assert summary["lost"] == 0
    assert figure_eight_summary(table(late_loop), FigureEightRule(70.0, 4.2, 7.0))["looping"] == 1


def test_the_boundaries_are_strict():
    # a span of exactly min_span_rad keeps the figure; a winding of exactly max_winding_rad is no loop
    exact = np.clip(T, 0.0, 4.2)
    summary = figure_eight_summary(table(exact), FigureEightRule(30.0, 4.2, 4.2))
    assert summary["lost"] == 0
    assert figure_eight_summary(table(exact), FigureEightRule(30.0, 4.2 + 1e-9, 4.2))["no_figure"] == 1
    assert figure_eight_summary(table(exact), FigureEightRule(30.0, 4.2, 4.2 - 1e-9))["looping"] == 1


def test_rows_in_any_order_give_the_same_answer():
    df = table(figure(), 0.5 * T)
    shuffled = df.sample(frac=1.0, random_state=3)
    pd.testing.assert_frame_equal(psi_excursions(shuffled, 30.0), psi_excursions(df, 30.0))


def test_bad_input_is_named():
    with pytest.raises(ValueError, match=r"needs the columns \['psi'\]"):
        psi_excursions(pd.DataFrame({"run": [0], "t": [0.0]}), 30.0)
    late = pd.DataFrame({"run": [0, 1], "t": [0.0, 40.0], "psi": [0.0, 0.0]})
    with pytest.raises(ValueError, match=r"runs \[1\] have no row in the figure-eight window"):
        psi_excursions(late, 30.0)
    with pytest.raises(ValueError, match=r"figure_eight.window_s = 0.0 must be > 0"):
        FigureEightRule(0.0, 4.2, 7.0)
    with pytest.raises(ValueError, match=r"figure_eight.min_span_rad = nan must be a finite number"):
        FigureEightRule(30.0, float("nan"), 7.0)
    assert FigureEightRule.from_config({"window_s": 30, "min_span_rad": 4.2, "max_winding_rad": 7}) == RULE
    assert FigureEightRule.from_config(RULE.as_config()) == RULE
