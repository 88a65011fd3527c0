"""Generic figures take their labels and units from the caller."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from bayesmpc.report.figures import campaign_figure


def test_campaign_figure_labels_come_from_the_caller():
    t = np.arange(5) * 0.5
    fig = campaign_figure(
        {"a": (0.02, 0.01, 0.04)},
        {"a": np.ones((3, 5))},
        t,
        np.zeros(5),
        target=0.05,
        ylabel="angle θ [rad]",
        time_unit="s",
    )
    ax_rate, ax_y = fig.axes
    assert ax_y.get_ylabel() == "angle θ [rad]"
    assert ax_y.get_xlabel() == "time [s]"
    assert any("target 5 %" in text.get_text() for text in ax_rate.get_legend().get_texts())
    plt.close(fig)
