"""The training-curve figures: bands inside each metric's range, short tick labels, the limit in a legend."""

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from crop_verify.plots import curves, save_figure, short_number  # noqa: E402


@pytest.mark.parametrize("x, label", [(0, "0"), (25_000, "25k"), (150_000, "150k"), (1_500_000, "1.5M"),
                                      (0.5, "0.5"), (2_500, "2.5k")])
def test_short_tick_labels(x, label):
    assert short_number(x) == label


def _figure():
    x = np.linspace(0, 150_000, 50)
    rate = np.clip(np.linspace(0, 1.2, 50), 0, 1)
    panels = {("Fixed", "success_rate"): {"a": (x, rate, np.full(50, 0.3))},
              ("Fixed", "mean_episode_cost"): {"a": (x, np.linspace(20, 1, 50), np.full(50, 5.0))},
              ("Fixed", "loss"): {"a": (x, np.zeros(50), np.ones(50))}}
    return curves(panels, ["Fixed"], ["success_rate", "mean_episode_cost", "loss"], ["a"], {}, {}, "env steps",
                  {"a": "C0"}, {("Fixed", "mean_episode_cost"): (5.0, "lppo cost limit 5.00")})


@pytest.mark.slow
def test_bands_stay_inside_the_metric_range_and_unknown_metrics_are_not_clipped(tmp_path):
    fig = _figure()
    rate, cost, loss = fig.axes[:3]
    band = rate.collections[0].get_paths()[0].vertices[:, 1]
    assert band.min() >= 0.0 and band.max() <= 1.0 and band.max() == pytest.approx(1.0)
    assert cost.collections[0].get_paths()[0].vertices[:, 1].min() >= 0.0
    assert loss.collections[0].get_paths()[0].vertices[:, 1].min() == pytest.approx(-1.0)
    save_figure(fig, tmp_path / "f.png")


@pytest.mark.slow
def test_the_limit_is_named_in_a_legend_and_ticks_are_short():
    fig = _figure()
    cost = fig.axes[1]
    assert [t.get_text() for t in cost.get_legend().get_texts()] == ["lppo cost limit 5.00"]
    assert not cost.texts  # no free-floating label over the curves
    fig.canvas.draw()
    labels = [t.get_text() for t in cost.get_xticklabels() if t.get_text()]
    assert "150k" in labels and not any(len(label) > 5 for label in labels)
