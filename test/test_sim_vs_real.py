"""Sim versus real: replay the real robot's recorded voltages through both models. A report
(the table is printed past pytest's capture), with sanity checks only."""
import numpy as np
import pytest

from cartpole_sim import physics, sim_vs_real, tasks

# Measured: the worst one-step (2 ms) RMSE is 4.2 % of the recording's std (ẋ, physical).
ONE_STEP_FRACTION_OF_SIGNAL = 0.10
# Measured: the fitted gravity term of the pole row matches the model's to 0.1 %.
GRAVITY_TERM_TOLERANCE = 0.05


@pytest.fixture(scope="module")
def recording():
    """The recording in the repository (data/): missing is a failure, never a skip."""
    path = sim_vs_real.find_data_file()
    assert path is not None, f"real data not found at {sim_vs_real.data_file_location()}"
    return sim_vs_real.load_recording(path)


@pytest.fixture(scope="module")
def report(recording):
    return sim_vs_real.compare_models(recording)


def test_report_table(report, capsys):
    """Print the error table to the terminal, past pytest's capture (the report itself)."""
    with capsys.disabled():
        print("\n" + sim_vs_real.format_report(report))


def test_recording_matches_our_conventions(recording):
    rollouts, ticks = recording.voltages.shape
    assert recording.states.shape == (rollouts, ticks + 1, 4)
    theta = recording.states[..., 1]
    assert np.all((theta >= -np.pi) & (theta <= np.pi))
    # swing-ups: start near hanging (θ = 0), end near upright (θ = ±π)
    assert np.all(np.abs(theta[:, 0]) < 0.5)
    assert np.all(tasks.distance_from_upright(theta[:, -1]) < 0.1)
    assert np.all((recording.settled >= 0) & (recording.settled < ticks // 10))


def test_errors_are_finite_and_complete(report):
    expected_models = set(physics.MODELS) | {sim_vs_real.BASELINE}
    assert set(report["models"]) == expected_models
    for measures in report["models"].values():
        assert len(measures["open_loop"]) == len(sim_vs_real.OPEN_LOOP_WINDOWS_S)
        assert len(measures["ahead"]) == len(sim_vs_real.AHEAD_TICKS)
        for spans in measures.values():
            for errors in spans.values():
                assert list(errors) == list(physics.STATE_NAMES)
                assert all(np.isfinite(value) and value >= 0 for value in errors.values())


@pytest.mark.parametrize("model", physics.MODELS)
def test_one_step_predictions_are_small(report, model):
    one_step = report["models"][model]["ahead"][sim_vs_real.ahead_label(1)]
    for name, error in one_step.items():
        assert error < ONE_STEP_FRACTION_OF_SIGNAL * report["signal_std"][name], name


def test_pole_gravity_term_confirms_the_angle_convention(report):
    """θ = 0 hanging in both: the fitted sin θ coefficient of the pole row has the model's
    sign and size (an upright-zero or flipped angle would change its sign)."""
    pole = report["equation_fit"]["pole"]
    gravity = pole["terms"].index("sin_theta")
    for model in physics.MODELS:
        assert pole["fit"][gravity] == pytest.approx(pole[model][gravity],
                                                     rel=GRAVITY_TERM_TOLERANCE)


def test_data_location_follows_the_environment_variable(tmp_path, monkeypatch):
    monkeypatch.setenv(sim_vs_real.DATA_ENV_VAR, str(tmp_path))
    assert sim_vs_real.data_file_location() == tmp_path / sim_vs_real.DATA_FILE
    assert sim_vs_real.find_data_file() is None
    monkeypatch.delenv(sim_vs_real.DATA_ENV_VAR)
    assert sim_vs_real.data_file_location() == sim_vs_real.REPO_ROOT / "data" / \
        sim_vs_real.DATA_FILE
