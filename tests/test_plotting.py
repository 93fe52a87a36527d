"""Quick checks of chaos_naf.runs.plotting (every helper returns a Figure) and of the intervals and
outcome criteria it draws on (chaos_naf.runs.outcomes: the t-interval, the Wilson interval)."""
import math

import matplotlib

matplotlib.use("Agg")  # the tests choose the backend; the package never does

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from chaos_naf.paper.network import NAFEnsemble  # noqa: E402
from chaos_naf.paper.region import BoxRegion  # noqa: E402
from chaos_naf.runs import outcomes, plotting  # noqa: E402

REGION = BoxRegion.around([0.994, 0.001], 1.0)


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def test_mean_confidence_interval_matches_hand_computation():
    values = np.array([1.0, 2.0, 4.0, 7.0])
    mean, low, high = outcomes.mean_confidence_interval(values, confidence=0.99)
    n = 4
    hand_mean = 3.5
    hand_sd = math.sqrt(((1 - 3.5) ** 2 + (2 - 3.5) ** 2 + (4 - 3.5) ** 2 + (7 - 3.5) ** 2) / (n - 1))
    t_995_df3 = 5.840909309733  # Student t quantile 0.995 with 3 degrees of freedom (tables)
    half = t_995_df3 * hand_sd / math.sqrt(n)
    assert mean == pytest.approx(hand_mean)
    assert low == pytest.approx(hand_mean - half, rel=1e-9)
    assert high == pytest.approx(hand_mean + half, rel=1e-9)


def test_mean_confidence_interval_ignores_nan_and_follows_axis():
    curves = np.array([[1.0, 2.0, 4.0, 7.0, np.nan],
                       [np.nan, np.nan, np.nan, np.nan, 5.0],
                       [np.nan] * 5])
    mean, low, high = outcomes.mean_confidence_interval(curves, 0.99, axis=1)
    ref_mean, ref_low, ref_high = outcomes.mean_confidence_interval(curves[0, :4], 0.99)
    assert mean[0] == pytest.approx(ref_mean) and low[0] == pytest.approx(ref_low)
    assert high[0] == pytest.approx(ref_high)
    assert mean[1] == 5.0 and np.isnan(low[1]) and np.isnan(high[1])  # one value: no interval
    assert np.isnan(mean[2]) and np.isnan(low[2])                      # none: no mean
    mean0, _, _ = outcomes.mean_confidence_interval(curves.T, 0.99, axis=0)
    np.testing.assert_allclose(mean0, mean, equal_nan=True)


def test_mean_confidence_interval_rejects_bad_confidence():
    with pytest.raises(ValueError, match="confidence"):
        outcomes.mean_confidence_interval([1.0, 2.0], confidence=1.5)


def test_plot_attractor_and_region_return_figures():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(500, 2))
    fig = plotting.plot_attractor(points, kept=points[:10], region=REGION, fixed_point=REGION.center)
    assert isinstance(fig, Figure)
    assert isinstance(plotting.plot_attractor(points), Figure)
    fig2, ax = plt.subplots()
    assert plotting.plot_region(REGION, ax) is fig2
    assert isinstance(plotting.plot_region(REGION, transformed=True), Figure)


def test_plot_learning_curve_returns_figure_with_nan():
    curves = np.random.default_rng(1).normal(size=(6, 5))
    curves[0, :] = np.nan
    curves[1, 1:] = np.nan
    fig = plotting.plot_learning_curve(curves, label="ours")
    assert isinstance(fig, Figure)
    assert isinstance(plotting.plot_learning_curve(curves[:, 0]), Figure)


def test_plot_time_response_returns_figure():
    trajectory = np.random.default_rng(2).normal(size=(21, 1, 2))  # closed_loop's (K+1, N, n) for one start
    inputs = np.zeros((20, 1, 1))
    fig = plotting.plot_time_response(trajectory, inputs, region=REGION)
    assert isinstance(fig, Figure) and len(fig.axes) == 3
    assert isinstance(plotting.plot_time_response(trajectory[:, None], inputs[:, None]), Figure)  # (K+1, 1, 1, n)
    with pytest.raises(ValueError, match="do not fit"):
        plotting.plot_time_response(trajectory, np.zeros((5, 1)))
    with pytest.raises(ValueError, match="several series"):
        plotting.plot_time_response(np.zeros((21, 2, 1, 2)), np.zeros((20, 2, 1, 1)))


def test_legend_enlarges_scatter_markers():
    fig, ax = plt.subplots()
    ax.scatter([0, 1], [0, 1], s=0.01, label="dots")
    result = plotting.legend(ax, marker_size=30.0)
    assert result.legend_handles[0].get_sizes()[0] == 30.0


def test_plot_control_map_accepts_functions_and_networks():
    fig = plotting.plot_control_map(lambda s: -s[:, 0] + 0.5 * s[:, 1] ** 2, REGION, points=11,
                                    mark=[0.006, -0.001])
    assert isinstance(fig, Figure)
    network = NAFEnsemble([np.random.default_rng(3), np.random.default_rng(4)], 2, 1)
    fig = plotting.plot_control_map(network, REGION, points=11, learner=1)
    assert isinstance(fig, Figure)
    image = fig.axes[0].images[0].get_array()
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 11), np.linspace(-1, 1, 11), indexing="xy"), -1)
    expected = network.act(np.broadcast_to(grid.reshape(-1, 2), (2, 121, 2)))[1, :, 0].reshape(11, 11)
    np.testing.assert_allclose(image, expected, rtol=1e-6)
    from chaos_naf.paper.controller import Controller

    weights = [t.detach()[1].numpy() for t in network.params]   # learner 1: W (in, out), b (1, out)
    single = [w if i % 2 == 0 else w.ravel() for i, w in enumerate(weights)]
    controller = Controller(single, network.mu_scale, REGION)
    fig = plotting.plot_control_map(controller, REGION, points=11)
    np.testing.assert_allclose(fig.axes[0].images[0].get_array(), expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="returned shape"):
        plotting.plot_control_map(lambda s: np.zeros(3), REGION, points=5)


def test_share_interval_is_wilson_and_stays_in_the_unit_interval():
    share, low, high = outcomes.share_confidence_interval([True] * 20, 0.99)
    assert share == 1.0 and high == 1.0 and 0.7 < low < 0.8     # Wilson: 20/20 -> [0.751, 1]
    share, low, high = outcomes.share_confidence_interval([True] * 50 + [False] * 50, 0.95)
    assert share == 0.5 and low == pytest.approx(0.4038, abs=1e-3) and high == pytest.approx(0.5962, abs=1e-3)
    with pytest.raises(ValueError, match="confidence"):
        outcomes.share_confidence_interval([True], confidence=0.0)
    with pytest.raises(ValueError, match="at least one"):
        outcomes.share_confidence_interval([])


def test_outcome_criteria_by_hand():
    final = {"capture_fraction": np.array([0.9, 0.89, 1.0, 1.0, 0.95]),
             "final_distance_to_true_fixed_point": np.array([5e-4, 5e-4, 2e-3, 5e-4, np.nan]),
             "steady_abs_u": np.array([5e-4, 5e-4, 5e-4, 2e-3, 5e-4])}
    assert outcomes.CAPTURE_SHARE == 0.9 and outcomes.PRECISION == 1e-3
    np.testing.assert_array_equal(outcomes.captures(final), [True, False, True, True, True])
    np.testing.assert_array_equal(outcomes.precise(final), [True, False, False, False, False])  # NaN: not precise
    np.testing.assert_array_equal(outcomes.precise(final, precision=3e-3), [True, False, True, True, False])


def test_precise_from_the_reference_start_by_hand():
    from chaos_naf.ours.maps import Henon
    from chaos_naf.paper.systems import GumowskiMira

    final = {"paper_start_final_state": np.array([[1.0005, 0.0], [1.0, 0.002], [1e-4, 0.0]]),
             "paper_start_final_input": np.array([[1e-4], [0.0], [-2e-3]])}
    np.testing.assert_array_equal(outcomes.precise_from_reference_start(final, GumowskiMira()), [True, False, False])

    class Unknown(Henon):
        def true_fixed_points(self):
            raise NotImplementedError

    with pytest.raises(ValueError, match="does not know its fixed points"):
        outcomes.precise_from_reference_start(final, Unknown())


def test_plotting_imports_without_torch():
    # drawing stored results needs no torch (1.4 s to import); the isinstance checks import it late
    import subprocess
    import sys

    code = "import sys, chaos_naf.runs.plotting; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"
