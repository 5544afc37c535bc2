"""Bilateral scenario keys with physical ranges, and the estimator's lag range checked against
the bilateral Smith history (issue 21 nits)."""
import pytest

from hil.cli.main import main


def check(capsys, *sets):
    argv = ["check", "bilateral5b-self-correcting-sine"]
    for s in sets:
        argv += ["--set", s]
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("key", ["operator.hand_stiffness_N_per_m", "operator.hand_damping_Ns_per_m",
                                 "bilateral.kf", "environment.stiffness_N_per_m",
                                 "environment.damping_Ns_per_m", "bilateral.cdob_cutoff_rad_s"])
def test_absurd_values_are_refused(capsys, key):
    code, _, err = check(capsys, f"{key}=1e308")
    assert code == 2, err
    assert key in err and "Traceback" not in err


def test_cdob_cutoff_above_nyquist_is_refused(capsys):
    code, _, err = check(capsys, "bilateral.cdob_cutoff_rad_s=4000")  # pi/1 ms = 3141.6
    assert code == 2 and "bilateral.cdob_cutoff_rad_s" in err and "Nyquist" in err, err


def test_max_lag_checked_against_the_bilateral_history(capsys):
    code, out, err = check(capsys, "estimator.max_lag_s=1.5", "bilateral.history_s=2")
    assert code == 0, err
    code, _, err = check(capsys, "estimator.max_lag_s=1.5")  # history_s 1 s by default
    assert code == 2
    assert "estimator.max_lag_s" in err and "bilateral.history_s" in err, err
    assert "controller.history_s" not in err


def test_the_shipped_values_pass(capsys):
    code, _, err = check(capsys)
    assert code == 0, err
