"""Probabilistic backpropagation (PBPNetwork)."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest
from scipy.stats import norm

from bayesmpc.errors import ArtifactError
from bayesmpc.learning.pbp import Layout, PBPNetwork, forward_np, kernels
from bayesmpc.learning.registry import regressor_class
from tests.learning.contract import RegressorContract, toy_data


class TestPBPContract(RegressorContract):
    @pytest.fixture
    def make_regressor(self):
        return lambda: PBPNetwork(hidden=(20,), n_epochs=5, seed=0)


def _sine(n: int, seed: int, noise_sd: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-3.0, 3.0, (n, 1))
    return X, np.sin(X[:, 0]) + noise_sd * rng.standard_normal(n)


@pytest.fixture(scope="module")
def sine_model() -> PBPNetwork:
    X, y = _sine(400, seed=0)
    return PBPNetwork(n_epochs=40, seed=0).fit(X, y)


# -- moment propagation and single updates ---------------------------------------------------
def test_forward_moments_exact_for_one_hidden_layer():
    """With one hidden layer the propagated output mean/variance are exact: Monte Carlo."""
    layout = Layout(2, (7,))
    rng = np.random.default_rng(1)
    m = rng.standard_normal(layout.n_weights)
    v = rng.uniform(0.05, 0.5, layout.n_weights)
    x = np.array([[0.4, -1.2]])
    mean, var = forward_np(m, v, x, layout)
    n = 400_000
    W = m + np.sqrt(v) * rng.standard_normal((n, layout.n_weights))
    (h, d), _ = layout.shapes
    W1 = W[:, : h * (d + 1)].reshape(n, d + 1, h).transpose(0, 2, 1)  # column-major layers
    W2 = W[:, h * (d + 1) :]
    z = np.maximum(0.0, W1 @ np.append(x[0], 1.0) / np.sqrt(d + 1))
    out = np.einsum("nj,nj->n", W2, np.hstack([z, np.ones((n, 1))])) / np.sqrt(h + 1)
    se = out.std() / np.sqrt(n)
    assert abs(mean[0] - out.mean()) < 6 * se
    se_var = np.sqrt(np.mean((out - out.mean()) ** 4) - out.var() ** 2) / np.sqrt(n)
    assert abs(var[0] - out.var()) < 6 * se_var


def _step(k, m, v, x, y, a, b):
    P = k.layout.n_weights
    out = np.asarray(k.step(np.concatenate([m, v, [a, b, 0.0, 0.0]]), np.r_[x, y])).ravel()
    return out[:P], out[P : 2 * P], out[2 * P], out[2 * P + 1], out[2 * P + 2 :]


def test_adf_step_increases_log_z_and_keeps_variances_positive():
    k = kernels(1, (10,))
    P = k.layout.n_weights
    rng = np.random.default_rng(0)
    for _ in range(25):
        m = 0.5 * rng.standard_normal(P)
        v = rng.uniform(0.01, 2.0) * np.ones(P)
        x, y, a, b = rng.standard_normal(1), 3.0 * rng.standard_normal(), 6.0, 6.0
        m1, v1, a1, b1, rejected = _step(k, m, v, x, y, a, b)
        assert np.all(v1 > 0) and np.all(rejected == 0)
        before = float(k.log_z(m, v, x, y, a, b))
        assert float(k.log_z(m1, v1, x, y, a1, b1)) > before
        assert float(k.log_z(m1, v1, x, y, a, b)) > before


def test_noise_update_approaches_conjugate_update():
    """Nearly deterministic weights and a large Gamma shape: Gamma(a + 1/2, b + r^2/2)."""
    k = kernels(1, (3,))
    P = k.layout.n_weights
    m, v = np.linspace(-1, 1, P), np.full(P, 1e-14)
    x, y, a, b = np.array([0.3]), 1.7, 1e5, 2e4
    r = y - forward_np(m, v, x[None, :], k.layout)[0][0]
    _, _, a1, b1, _ = _step(k, m, v, x, y, a, b)
    assert a1 - a == pytest.approx(0.5, rel=1e-3)
    assert b1 - b == pytest.approx(r * r / 2, rel=1e-3)


def test_invalid_update_is_rejected_and_old_values_kept():
    k = kernels(1, (4,))
    P = k.layout.n_weights
    m, v = np.linspace(-1, 1, P), np.full(P, 0.5)
    m1, v1, a1, b1, rejected = _step(k, m, v, np.array([0.2]), np.nan, 6.0, 6.0)
    assert np.array_equal(m1, m) and np.array_equal(v1, v) and (a1, b1) == (6.0, 6.0)
    assert rejected.tolist() == [P, 1]


def test_prior_ep_step_approaches_conjugate_update():
    """A precisely known weight w and a large shape: lambda gets Gamma(a + 1/2, b + w^2/2)."""
    k = kernels(1, (2,))
    a, b, w = 1e5, 1e5, 0.7
    lam, out = k.prior_step([a, b, 0.0], [w, 1e-12, 0.0, 0.0, 0.0, 0.0])
    lam, out = np.asarray(lam).ravel(), np.asarray(out).ravel()
    assert lam[0] - a == pytest.approx(0.5, rel=1e-3)
    assert lam[1] - b == pytest.approx(w * w / 2, rel=1e-3)
    assert out[0] == pytest.approx(w, abs=1e-10) and 0 < out[1] <= 1e-12
    np.testing.assert_allclose(out[4:], lam[:2] - [a, b], rtol=1e-12)  # new factor's Gamma part
    assert lam[2] == 0


def test_prior_ep_step_rejects_invalid_cavity():
    k = kernels(1, (2,))
    w = [0.3, 0.5, 3.0, 0.0, 0.0, 0.0]  # factor precision 3 > posterior precision 2
    lam, out = k.prior_step([6.0, 6.0, 0.0], w)
    assert np.asarray(lam).ravel().tolist() == [6.0, 6.0, 1.0]
    assert np.asarray(out).ravel().tolist() == w


def test_initial_posterior_is_the_prior_marginal():
    model = PBPNetwork(hidden=(5,), prior_weight_shape=4.0, prior_weight_rate=3.0, seed=3)
    layout = Layout(2, (5,))
    model._initial_posterior(layout, np.random.default_rng(3))
    np.testing.assert_allclose(model._v, 3.0 / (4.0 - 1.0))
    assert model._weight_gamma == (4.0, 3.0) and np.all(model._m != 0)


# -- fitted behaviour ------------------------------------------------------------------------
def test_sine_intervals_calibrated(sine_model):
    rng = np.random.default_rng(99)
    X = rng.uniform(-3.0, 3.0, (4000, 1))
    y = np.sin(X[:, 0]) + 0.3 * rng.standard_normal(4000)
    mean, var = sine_model.predict(X, include_noise=True)
    covered = np.mean(np.abs(y - mean) <= norm.ppf(0.95) * np.sqrt(var))
    assert 0.85 <= covered <= 0.95
    assert np.sqrt(np.mean((mean - np.sin(X[:, 0])) ** 2)) < 0.1


def test_epistemic_variance_grows_away_from_data(sine_model):
    _, var_in = sine_model.predict(np.linspace(-2.5, 2.5, 51)[:, None])
    _, var_out = sine_model.predict(np.array([[-9.0], [9.0]]))
    assert np.all(var_out > 10 * var_in.max())


def test_noise_variance_and_summary(sine_model):
    a, b = sine_model.noise_gamma
    scale = sine_model._y_scaler.scale[0]
    assert sine_model.noise_variance_standardized == pytest.approx(b / (a - 1))
    assert sine_model.noise_variance == pytest.approx(b / (a - 1) * scale**2)
    assert 0.2**2 < sine_model.noise_variance < 0.4**2
    s = sine_model.summary()
    assert s["kind"] == "bnn" and s["architecture"] == [1, 50, 1] and s["n_epochs"] == 40
    assert s["hyperpriors"] == {"weight_precision": [6.0, 6.0], "noise_precision": [6.0, 6.0]}
    assert s["noise_variance"] == sine_model.noise_variance
    assert s["weight_prior_gamma"] == list(sine_model.weight_prior_gamma)
    assert sine_model.weight_prior_gamma != (6.0, 6.0)  # refined by EP
    assert s["fit_seconds"] == sine_model.fit_seconds > 0
    assert s["rejected_updates"]["weight_fraction"] < 0.01


def test_save_load_keeps_summary(sine_model, tmp_path):
    sine_model.save(tmp_path / "bnn")
    loaded = PBPNetwork.load(tmp_path / "bnn")
    assert loaded.summary() == sine_model.summary()
    assert loaded.hidden == (50,) and loaded.n_epochs == 40


def test_two_hidden_layers_casadi_matches_predict():
    X, y = toy_data(60)
    model = PBPNetwork(hidden=(8, 6), n_epochs=3, seed=1).fit(X, y)
    f = model.to_casadi(include_noise=True)
    Xt, _ = toy_data(10, seed=5)
    mean, var = model.predict(Xt, include_noise=True)
    for i in range(Xt.shape[0]):
        m, v = f(Xt[i])
        assert abs(float(m) - mean[i]) <= 1e-10 * max(1.0, abs(mean[i]))
        assert abs(float(v) - var[i]) <= 1e-10 * max(1.0, var[i])
    x = ca.SX.sym("x", 2)
    assert ca.jacobian(f(x)[0], x).shape == (1, 2)


@pytest.mark.parametrize("hidden", [(8,), (8, 6)])
def test_closed_form_gradient_equals_differentiating_the_moments(hidden):
    """to_casadi_with_gradient (forward-propagated moment derivatives, over one and two
    hidden layers) against CasADi's derivative of to_casadi, and the generic batch."""
    X, y = toy_data(60)
    model = PBPNetwork(hidden=hidden, n_epochs=3, seed=1).fit(X, y)
    x = ca.SX.sym("x", 2)
    mean, var = model.to_casadi(include_noise=True)(x)
    ad = ca.Function("ad", [x], [mean, var, ca.jacobian(mean, x).T])
    closed = model.to_casadi_with_gradient(include_noise=True)
    assert closed.name_out() == ["mean", "var", "grad"]
    Xt, _ = toy_data(12, seed=5)
    Xt = np.vstack([Xt, 6.0 * Xt[:3]])  # some far outside the data
    for xi in Xt:
        for got, want in zip(closed(xi), ad(xi), strict=True):
            np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-9, atol=1e-12)
    m, g, v = model.predict_with_gradient(Xt)
    np.testing.assert_allclose(g[0], np.array(ad(Xt[0])[2]).ravel(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose((m, v), model.predict(Xt), rtol=1e-10, atol=1e-12)


def test_generic_batch_gradient_keeps_a_bounded_number_of_maps():
    """predict_with_gradient maps the gradient form once per input count and keeps only
    the last GRADIENT_MAPS_KEPT counts; every count still matches predict."""
    from bayesmpc.learning.base import GRADIENT_MAPS_KEPT

    X, y = toy_data(60)
    model = PBPNetwork(hidden=(6,), n_epochs=2, seed=2).fit(X, y)
    Xt, _ = toy_data(GRADIENT_MAPS_KEPT + 3, seed=6)
    for n in range(1, GRADIENT_MAPS_KEPT + 3):
        m, _, v = model.predict_with_gradient(Xt[:n])
        np.testing.assert_allclose((m, v), model.predict(Xt[:n]), rtol=1e-10, atol=1e-12)
    maps = model._casadi_cache["gradient_maps"]
    assert sorted(maps) == list(range(3, GRADIENT_MAPS_KEPT + 3))
    first = maps[GRADIENT_MAPS_KEPT + 2]
    model.predict_with_gradient(Xt)
    assert model._casadi_cache["gradient_maps"][GRADIENT_MAPS_KEPT + 2] is first


def test_same_seed_same_model_different_seed_differs():
    X, y = toy_data(80)
    Xt, _ = toy_data(20, seed=4)
    p1 = PBPNetwork(hidden=(10,), n_epochs=4, seed=7).fit(X, y).predict(Xt)
    p2 = PBPNetwork(hidden=(10,), n_epochs=4, seed=7).fit(X, y).predict(Xt)
    p3 = PBPNetwork(hidden=(10,), n_epochs=4, seed=8).fit(X, y).predict(Xt)
    assert np.array_equal(p1[0], p2[0]) and np.array_equal(p1[1], p2[1])
    assert not np.array_equal(p1[0], p3[0])


def test_registry_kind():
    assert regressor_class("bnn") is PBPNetwork


# -- errors ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_epochs": 0}, "n_epochs"),
        ({"n_epochs": -3}, "n_epochs"),
        ({"hidden": ()}, "hidden"),
        ({"hidden": (50, 0)}, r"hidden\[1\]"),
        ({"prior_weight_shape": 0.0}, "prior_weight_shape"),
        ({"prior_weight_shape": 1.0}, "prior_weight_shape"),
        ({"prior_weight_rate": -1.0}, "prior_weight_rate"),
        ({"prior_noise_shape": -6.0}, "prior_noise_shape"),
        ({"prior_noise_rate": 0.0}, "prior_noise_rate"),
        ({"prior_noise_rate": float("nan")}, "prior_noise_rate"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PBPNetwork(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"n_epochs": 2.5}, "n_epochs"), ({"hidden": 50}, "hidden"), ({"hidden": (5.0,)}, "hidden")],
)
def test_bad_setting_types(kwargs, match):
    with pytest.raises(TypeError, match=match):
        PBPNetwork(**kwargs)


def test_constant_target_rejected():
    X, _ = toy_data()
    with pytest.raises(ValueError, match="constant"):
        PBPNetwork(n_epochs=1).fit(X, np.full(X.shape[0], 2.5))


def test_settings_are_keyword_only():
    with pytest.raises(TypeError):
        PBPNetwork((50,))  # type: ignore[misc]


@pytest.mark.slow
def test_jit_gives_identical_model_and_is_recorded_in_the_model_file(tmp_path):
    X, y = _sine(60, seed=2)
    plain = PBPNetwork(hidden=(4,), n_epochs=3, seed=0).fit(X, y)
    jitted = PBPNetwork(hidden=(4,), n_epochs=3, seed=0, jit=True).fit(X, y)
    assert np.array_equal(plain.weight_means, jitted.weight_means)
    assert np.array_equal(plain.weight_variances, jitted.weight_variances)
    jitted.save(tmp_path / "bnn")
    assert PBPNetwork.load(tmp_path / "bnn").jit is True
    plain.save(tmp_path / "plain")
    assert PBPNetwork.load(tmp_path / "plain").jit is False


def _edit_header(path, edit):
    header = json.loads(path.read_text())
    edit(header["meta"])
    path.write_text(json.dumps(header))


def test_model_file_without_state_version_loads_with_jit_off(sine_model, tmp_path):
    """A file of state version 1 (before ``jit`` was a setting) still loads."""
    sine_model.save(tmp_path / "bnn")

    def to_version_1(meta):
        del meta["state_version"]
        del meta["settings"]["jit"]

    _edit_header(tmp_path / "bnn.json", to_version_1)
    old = PBPNetwork.load(tmp_path / "bnn")
    assert old.jit is False
    assert old.summary() == sine_model.summary()


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda meta: meta.update(state_version=7), "state_version 7"),
        (lambda meta: meta["settings"].pop("jit"), "jit"),
        (lambda meta: meta["settings"].update(jit="yes"), "jit must be True or False"),
    ],
)
def test_bad_jit_record_is_an_artifact_error(sine_model, tmp_path, edit, match):
    sine_model.save(tmp_path / "bnn")
    _edit_header(tmp_path / "bnn.json", edit)
    with pytest.raises(ArtifactError, match=match):
        PBPNetwork.load(tmp_path / "bnn")


def test_jit_must_be_a_bool():
    with pytest.raises(TypeError, match="jit must be True or False"):
        PBPNetwork(jit=1)
