"""Injected gross outliers (2 mm, 5 % of the measurements, one repeat per pose so nothing averages them
away) are flagged by the robust fit; flagged and refitted, the identified parameters stay within their
standard errors of a fit on the clean data, where a plain least-squares fit is pulled far off."""

from __future__ import annotations

from pathlib import Path

from calsvc.faults import scenarios


def test_outliers_are_flagged_and_do_not_move_the_parameters(tmp_path: Path) -> None:
    fig = scenarios.outliers(tmp_path, poses=120, rate=0.05, size=2e-3, seed=5)
    assert fig["injected"] >= 4 and fig["in_journal"] == fig["injected"]  # they all reached the journal
    assert fig["flagged_injected"] == fig["injected"] and fig["false_flags"] == 0
    assert fig["compared"] == fig["parameters"] >= 25  # every identified parameter, one common parameterisation
    # The outliers matter: plain least squares is pulled many standard errors off ...
    # (a little less than before the priors: the noise estimate the outliers inflate lets the priors hold the
    # plain fit back somewhat)
    assert fig["plain_max_shift_se"] > 3.0 and fig["plain_prediction_rms"] > 50e-6
    # ... the robust loss alone keeps every parameter within 2.5 SE and its predictions at less than half the
    # plain fit's distance from the clean fit ...
    # (The Motta world now also has compliance and reducer errors, 0.23 mm RMS after a geometric fit that
    # the losses weigh differently: the prediction figures are relative to the plain fit's; with the old
    # maximum-likelihood fit they were 68 um robust and 14 um refitted on this world, as now.)
    assert fig["robust_max_shift_se"] < 2.5 and fig["robust_median_shift_se"] < 1.0
    assert fig["robust_prediction_rms"] < 0.5 * fig["plain_prediction_rms"]
    # ... and refitted without what it flagged, within one standard error.
    assert fig["refit_max_shift_se"] < 1.0 and fig["refit_prediction_rms"] < 0.15 * fig["plain_prediction_rms"]
    assert fig["refit_mahalanobis"] < 2.0 < 10.0 < fig["plain_mahalanobis"]
    assert fig["moves"] >= 2 * fig["poses"] and fig["limit_violations"] == 0  # sent and received
