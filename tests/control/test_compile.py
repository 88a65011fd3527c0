"""The on-disk cache of compiled CasADi functions."""

import casadi as ca
import numpy as np
import pytest

from bayesmpc.control import compile as jit

needs_cc = pytest.mark.skipif(not jit.compiler_available(), reason="no C compiler")


def _fn(scale: float) -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function("cached_fn", [x], [scale * ca.sin(x), ca.sumsqr(x)], ["x"], ["y", "n"])


@needs_cc
def test_second_build_reuses_the_compiled_library(tmp_path, monkeypatch):
    monkeypatch.setenv(jit.CACHE_ENV, str(tmp_path))
    calls = []
    run = jit.subprocess.run

    def counting_run(*args, **kwargs):
        calls.append(args)
        return run(*args, **kwargs)

    monkeypatch.setattr(jit.subprocess, "run", counting_run)
    f = jit.maybe_jit(_fn(2.0), True)
    assert len(calls) == 1
    libs = list(tmp_path.glob("cached_fn_*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    g = jit.maybe_jit(_fn(2.0), True)  # same content: loaded, not compiled
    assert len(calls) == 1
    assert libs[0].stat().st_mtime_ns == mtime
    x = np.array([0.1, -0.4, 2.0])
    for h in (f, g):
        y, n = h(x)
        np.testing.assert_allclose(np.array(y).ravel(), 2.0 * np.sin(x), rtol=1e-14)
        assert float(n) == pytest.approx(np.sum(x**2))
    assert f.name_in() == ["x"] and f.name_out() == ["y", "n"]
    jit.maybe_jit(_fn(3.0), True)  # other content: a new library
    assert len(calls) == 2
    assert len(list(tmp_path.glob("cached_fn_*.so"))) == 2
    assert not list(tmp_path.glob(".build_*"))  # no leftovers


def test_cache_folder_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv(jit.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert jit.cache_directory() == tmp_path / "bayesmpc" / "jit"
    monkeypatch.setenv(jit.CACHE_ENV, str(tmp_path / "mine"))
    assert jit.cache_directory() == tmp_path / "mine"


def test_disabled_jit_returns_the_function_itself():
    f = _fn(1.0)
    assert jit.maybe_jit(f, False) is f


def test_buffered_function_equals_the_casadi_call():
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 1)
    # a structurally sparse output (zeros) and a dense one, mapped with a broadcast input
    stage = ca.Function("st", [x, p], [ca.vertcat(x[0] * p, 0, x[1]), ca.sumsqr(x) * p])
    fn = stage.map(4)
    buffered = jit.BufferedFunction(fn)
    X = np.arange(8.0).reshape(2, 4)
    for P in (np.array([2.0]), np.array([[1.0, 2.0, 3.0, 4.0]])):
        got = buffered(X, P)
        want = [np.array(o) for o in fn(X, P)]
        for g, w in zip(got, want, strict=True):
            assert g.shape == w.shape
            np.testing.assert_array_equal(g, w)
    with pytest.raises(ValueError, match="expected shape"):
        buffered(np.zeros(3), np.zeros(1))
    with pytest.raises(TypeError, match="takes 2 arguments"):
        buffered(X)


@needs_cc
def test_jit_mpc_compiles_the_first_guess_models_and_steps_as_without(tmp_path, monkeypatch):
    """With ``jit`` the first guess's rollout runs compiled stage models, built with the
    controller (not in its first step); the first step is the same as without."""
    from bayesmpc import MPC, TrackingOCP

    monkeypatch.setenv(jit.CACHE_ENV, str(tmp_path))
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("p")
    f = ca.Function("f", [x, u, p], [ca.vertcat(x[0] + 0.1 * x[1], 0.9 * x[1] + 0.1 * ca.sin(u))])
    ocp = TrackingOCP(step=f, horizon=6, Q=[1.0, 1.0], Qt=[1.0, 1.0], R=[0.1], Rc=[0.0],
                      x_lb=[-5.0, -5.0], x_ub=[5.0, 5.0], u_lb=[-1.0], u_ub=[1.0],
                      x_scale=[1.0, 1.0], u_scale=[1.0])  # fmt: skip
    u0 = {}
    for compiled in (False, True):
        mpc = MPC(ocp, 1.0, [1.0, 0.0], [0.0], solver="rti", jit=compiled)
        (guess_step,) = mpc._guess_steps.values()
        assert guess_step.function.is_a("External") == compiled
        u0[compiled] = mpc.make_step(np.array([0.0, 0.5]), np.array([0.0]))
    np.testing.assert_allclose(u0[True], u0[False], atol=1e-9)
