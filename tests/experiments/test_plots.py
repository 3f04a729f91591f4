"""Figures from the result files: band clipping, the KL axis, the new figures, bad files."""

import numpy as np
import pytest

from rimeo_ppl.experiments.plots import (
    kl_linthresh,
    plot_reliability,
    plot_sorting,
    session_band,
)
from rimeo_ppl.experiments.results import ResultsFileError, read_results_csv, rows_from_tidy
from rimeo_ppl.experiments.summary import mean_ci


def test_mean_ci_is_the_student_t_interval():
    from scipy import stats

    x = np.array([[0.1, 1.0], [0.4, 1.0], [0.9, 1.0]])
    mean, half = mean_ci(x)
    lo, hi = stats.t.interval(0.95, 2, loc=x[:, 0].mean(), scale=stats.sem(x[:, 0]))
    assert mean[0] == pytest.approx(x[:, 0].mean())
    assert half[0] == pytest.approx((hi - lo) / 2) and half[1] == 0.0
    assert mean_ci(x[:1])[1].tolist() == [0.0, 0.0]  # one run: no interval


def test_bands_are_clipped_to_the_metric_range():
    lba = np.array([[1.0, 0.0], [0.6, 0.4], [1.0, 0.0]])
    mean, lo, hi = session_band(lba, "lba")
    assert (hi <= 1.0).all() and (lo >= 0.0).all() and hi[0] == 1.0 and lo[1] == 0.0
    raw = mean_ci(lba)
    assert raw[0][0] + raw[1][0] > 1.0  # the unclipped band would leave [0, 1]
    kl = np.array([[1e-3], [5.0], [1e-3]])
    assert session_band(kl, "kl")[1][0] == 0.0


def test_kl_axis_keeps_the_oracle_in_the_linear_part():
    learners = [np.array([12.0, 8.0]), np.array([0.3, 0.05])]
    oracle = np.array([1e-6, 1e-6])
    assert kl_linthresh(learners + [oracle]) == pytest.approx(0.01)
    assert kl_linthresh([oracle]) < 1e-5


def test_results_csv_errors_name_the_file_and_line(tmp_path):
    p = tmp_path / "results.csv"
    with pytest.raises(ResultsFileError, match="not found"):
        read_results_csv(p)
    p.write_text("a,b\n")
    with pytest.raises(ResultsFileError, match="expected the header"):
        read_results_csv(p)
    p.write_text("experiment,method,run,session,metric,value\nx,rimeo,0,1,lba,0.5\n"
                 "x,rimeo,zero,1,lba,0.5\n")
    with pytest.raises(ResultsFileError, match="line 3"):
        read_results_csv(p)


def test_reliability_and_sorting_figures(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {"true_reliability": np.full((3, 4), 0.8),
              "rimeo.reliability": rng.uniform(0.7, 0.9, size=(3, 2, 4)),
              "obs_feature_names": np.array(["a", "b", "c", "d"])}
    assert plot_reliability(arrays, tmp_path, "x").stat().st_size > 5000
    assert plot_reliability({"true_reliability": arrays["true_reliability"]}, tmp_path) is None
    rows = [("onion-sorting", m, r, None, f"sorting_{k}", v) for m in ("rimeo", "expert")
            for r in range(2) for k, v in (("TP", 2), ("FP", 1), ("TN", 3), ("FN", 0),
                                           ("precision", 2 / 3), ("recall", 1.0))]
    rows.append(("onion-sorting", "rimeo", 0, 1, "lba", 0.5))
    assert plot_sorting(rows_from_tidy(rows), tmp_path, "onion-sorting").exists()
    assert plot_sorting(rows_from_tidy(rows[-1:]), tmp_path) is None


