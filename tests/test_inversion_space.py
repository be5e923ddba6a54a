"""Parameter spaces and observations: conversions, bounds, and the messages of user mistakes."""

import numpy as np
import pytest

from inversion import Categorical, Integer, ObservationBlock, Observations, Real, Space
from inversion.observations import PredictionError
from softscope.errors import InputError


def make_space():
    return Space([Real("E", 1e2, 1e10, log=True, unit="Pa"), Real("C", 0.0, 50.0, unit="mm"),
                  Integer("n", 1, 4), Categorical("law", ("neo-hooke", "svk"))])


def test_log_parameter_searches_in_decades():
    sp = make_space()
    z = sp.to_search({"E": 1e6, "C": 10.0, "n": 3, "law": "svk"})
    np.testing.assert_allclose(z, [6.0, 10.0, 3.0, 1.0])
    np.testing.assert_allclose(sp.lower, [2, 0, 1, 0])
    np.testing.assert_allclose(sp.upper, [10, 50, 4, 1])
    back = sp.from_search(z)
    assert back["E"] == pytest.approx(1e6, rel=1e-12) and back["n"] == 3 and back["law"] == "svk"
    assert sp.coordinate_label(0) == "log10 E"


def test_sobol_design_fills_the_log_range_evenly():
    sp = make_space()
    Z = sp.sample(256, np.random.default_rng(0))
    assert Z.shape == (256, 4)
    assert np.all(Z >= sp.lower) and np.all(Z <= sp.upper)
    # a quarter of the decades below 1e4 Pa gets a quarter of the points (a linear
    # design would put ~1e-6 of them there)
    assert 0.2 < np.mean(Z[:, 0] < 4.0) < 0.3
    # every integer level and category gets its share
    assert set(np.unique(Z[:, 2])) == {1, 2, 3, 4}
    assert min(np.mean(Z[:, 2] == k) for k in (1, 2, 3, 4)) > 0.2
    assert 0.4 < np.mean(Z[:, 3] == 1) < 0.6
    assert np.allclose(Z[:, 2], np.round(Z[:, 2]))


@pytest.mark.parametrize("params, words", [
    ({"E": 1e11, "C": 1.0, "n": 1, "law": "svk"}, ["E", "outside", "1e+10"]),
    ({"E": 1e5, "C": 1.0, "n": 1}, ["missing", "law"]),
    ({"E": 1e5, "C": 1.0, "n": 1, "law": "svk", "x": 2}, ["unknown", "x"]),
    ({"E": 1e5, "C": 1.0, "n": 2.5, "law": "svk"}, ["n", "outside"]),
    ({"E": 1e5, "C": 1.0, "n": 1, "law": "ogden"}, ["law", "ogden"]),
    ({"E": 1e5, "C": float("nan"), "n": 1, "law": "svk"}, ["C", "finite"]),
])
def test_bad_params_raise_input_error_naming_the_field(params, words):
    with pytest.raises(InputError) as e:
        make_space().to_search(params)
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize("build, words", [
    (lambda: Real("E", 0.0, 1e6, log=True), ["E", "log", "> 0"]),
    (lambda: Real("C", 5.0, 5.0), ["C", "low", "<"]),
    (lambda: Integer("n", 1.5, 3), ["n", "integer"]),
    (lambda: Categorical("law", ("a",)), ["law", "two"]),
    (lambda: Space([Real("a", 0, 1), Real("a", 0, 2)]), ["unique", "a"]),
    (lambda: Space([]), ["empty"]),
])
def test_bad_spaces_raise_input_error(build, words):
    with pytest.raises(InputError) as e:
        build()
    for w in words:
        assert w in str(e.value)


def test_space_round_trips_through_dict():
    sp = make_space()
    sp2 = Space.from_dict(sp.to_dict())
    assert sp2.to_dict() == sp.to_dict()


def test_observation_blocks_combine_into_weighted_residuals():
    pins = np.arange(24, dtype=float).reshape(2, 4, 3)
    force = np.array([1.0, 2.0])
    obs = Observations([ObservationBlock("pins", pins, 0.5), ObservationBlock("force", force, 0.1)])
    assert obs.size == 26 and obs.names == ("pins", "force")
    pred = {"pins": pins + 0.5, "force": force - 0.1}
    r = obs.residuals(pred)
    np.testing.assert_allclose(r[:24], -1.0)
    np.testing.assert_allclose(r[24:], 1.0)
    # a flat prediction in block order gives the same
    flat = np.concatenate([pred["pins"].ravel(), pred["force"]])
    np.testing.assert_allclose(obs.residuals(flat), r)
    assert obs.locate(24) == ("force", (0,))
    assert obs.split(flat)["pins"].shape == (2, 4, 3)


def test_missing_observations_are_left_out_not_filled():
    y = np.array([1.0, np.nan, 3.0])
    obs = Observations.single(y, 1.0)
    assert obs.n_observed == 2 and obs.n_missing == 1
    r = obs.residuals(np.array([0.0, 123.0, 0.0]))  # the prediction at the NaN is ignored
    np.testing.assert_allclose(r, [1.0, 3.0])


def test_prediction_mismatch_is_a_prediction_error():
    obs = Observations.single(np.zeros((2, 3)), 1.0, name="pins")
    with pytest.raises(PredictionError, match="6"):
        obs.residuals(np.zeros(5))
    with pytest.raises(PredictionError, match="pins"):
        obs.residuals(np.array([0, 0, np.nan, 0, 0, 0.0]))
    with pytest.raises(PredictionError, match="lacks"):
        obs.residuals({"force": np.zeros(6)})


@pytest.mark.parametrize("sigma, words", [(0.0, ["sigma", "> 0"]), (np.ones(4), ["broadcast"])])
def test_bad_sigma_is_an_input_error(sigma, words):
    with pytest.raises(InputError) as e:
        ObservationBlock("pins", np.zeros(3), sigma)
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize("kwargs, words", [
    (dict(budget=0), ["budget"]),
    (dict(executor="gpu"), ["executor", "gpu"]),
    (dict(acquisition="pi"), ["acquisition", "mgf"]),
    (dict(batch_size=0), ["batch_size"]),
    (dict(polish_budget=500), ["polish_budget"]),
])
def test_optimize_rejects_bad_arguments_with_input_errors(kwargs, words):
    from inversion import optimize
    from inversion.problems import Rosenbrock

    prob = Rosenbrock()
    with pytest.raises(InputError) as e:
        optimize(prob, prob.space, prob.observations(), **{"budget": 10, **kwargs})
    for w in words:
        assert w in str(e.value)


# ------------------------------------------------------------------ linear constraints
def box_space(*constraints):
    return Space([Real("E_b", 1e2, 1e10, log=True, unit="Pa"),
                  Real("E_a", 1e2, 1e10, log=True, unit="Pa"),
                  Real("C", 0.0, 50.0, unit="mm"), Real("W", 0.0, 25.0, unit="mm")],
                 constraints=list(constraints))


def test_constraints_act_on_physical_values_and_the_design_respects_them():
    sp = box_space("C - W >= 0", "E_a > E_b")
    z = lambda eb, ea, c, w: np.array([np.log10(eb), np.log10(ea), c, w])  # noqa: E731
    assert sp.feasible(z(1e3, 1e6, 40.0, 10.0))
    assert not sp.feasible(z(1e6, 1e3, 40.0, 10.0))        # the label swap
    assert not sp.feasible(z(1e3, 1e6, 15.0, 20.0))        # C - W < 0
    assert sp.feasible(z(1e3, 1e6, 15.0, 15.0))            # >= includes the boundary
    assert sp.violated({"E_b": 1e6, "E_a": 1e3, "C": 1.0, "W": 2.0}) == ["C - W >= 0",
                                                                           "E_a > E_b"]
    Z = sp.sample(64, np.random.default_rng(3))
    assert Z.shape == (64, 4) and sp.feasible(Z).all()
    assert np.all(Z >= sp.lower) and np.all(Z <= sp.upper)
    # about half of the box is E_a > E_b: the design still spreads over all of that half
    assert np.ptp(Z[:, 1] - Z[:, 0]) > 5.0
    np.testing.assert_array_equal(Z, sp.sample(64, np.random.default_rng(3)))
    # chained, scaled and divided forms; a journal's space round-trips with its constraints
    sp2 = box_space("0 <= C - W <= 20", "2 * W <= C + 10", "E_a / 10 >= E_b")
    assert [c.text for c in sp2.constraints] == ["0 <= C - W", "C - W <= 20",
                                                  "2 * W <= C + 10", "E_a / 10 >= E_b"]
    assert Space.from_dict(sp2.to_dict()).to_dict() == sp2.to_dict()
    assert not sp2.feasible(z(1e3, 5e3, 30.0, 15.0)) and sp2.feasible(z(1e3, 2e4, 30.0, 15.0))
    assert not sp2.feasible(z(1e3, 2e4, 40.0, 10.0))  # C - W > 20
    assert "C - W >= 0" in repr(sp)


@pytest.mark.parametrize("constraint, words", [
    ("C - W", ["'C - W'", "comparison"]),
    ("C * W >= 0", ["not linear", "product"]),
    ("C / W >= 1", ["not linear", "divides"]),
    ("C - O >= 0", ["'O'", "not a parameter", "E_b, E_a, C, W"]),
    ("E_a == E_b", ["only >=", "equality"]),
    ("3 >= 1", ["names no parameter"]),
    ("C - W >= 60", ["exclude", "C - W >= 60"]),
    ("C - W >=", ["syntax"]),
    ("abs(C) >= 1", ["not a linear expression", "abs(C)"]),
    (3, ["must be a text"]),
])
def test_malformed_constraints_are_input_errors_naming_them(constraint, words):
    with pytest.raises(InputError) as e:
        box_space(constraint)
    for w in words:
        assert w in str(e.value)


def test_categorical_parameters_cannot_be_constrained():
    with pytest.raises(InputError, match="categorical"):
        Space([Real("a", 0, 1), Categorical("law", ("x", "y"))], constraints=["law > a"])


class TwoOptima:
    """Residuals ``(a + b - 4, a b - 3)``: zero at (1, 3) and at (3, 1), a label swap."""

    def __call__(self, params):
        a, b = float(params["a"]), float(params["b"])
        return np.array([a + b - 4.0, a * b - 3.0])


@pytest.mark.parametrize("constraint, want", [("a > b", (3.0, 1.0)), ("b >= a", (1.0, 3.0))])
def test_optimize_never_simulates_outside_the_constraints_and_picks_the_labelling(
        constraint, want):
    from inversion import optimize

    sp = Space([Real("a", 0.0, 5.0), Real("b", 0.0, 5.0)], constraints=[constraint])
    seen = []

    class Counting(TwoOptima):
        def __call__(self, params):
            seen.append((params["a"], params["b"]))
            return super().__call__(params)

    res = optimize(Counting(), sp, Observations.single(np.zeros(2), 1e-3), budget=120,
                   batch_size=5, executor="serial", seed=0)
    assert seen and all(sp.violated({"a": a, "b": b}) == [] for a, b in seen)
    assert all(sp.feasible(np.asarray(t.z)) for t in res.trials)
    assert {t.phase for t in res.trials} >= {"design", "bo", "polish"}
    np.testing.assert_allclose([res.best_params["a"], res.best_params["b"]], want, atol=1e-4)


def test_one_optimum_along_a_curved_valley_is_one_family_a_separate_one_stays():
    from inversion.identifiability import linked_families

    # points 0-5 curve away from the best point (the origin) in small steps: one family,
    # though the far end is 5 steps away; points 6-7 are a separate optimum
    arc = [np.array([0.6 * k, 0.05 * k * k]) for k in range(1, 6)] + [np.array([0.3, -0.6])]
    far = [np.array([10.0, 10.0]), np.array([10.5, 10.2])]
    fams = linked_families(arc + far, 1.0)
    assert fams == [(True, [0, 1, 2, 3, 4, 5]), (False, [6, 7])]
    assert linked_families([np.array([5.0, 0.0])], 1.0) == [(False, [0])]
