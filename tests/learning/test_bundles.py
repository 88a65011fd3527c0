"""load_models: one bundle per kind, from a directory or from the same files in memory."""

from __future__ import annotations

import numpy as np
import pytest

from bayesmpc.errors import ArtifactError, MissingInputError
from bayesmpc.learning.bundles import load_models, present_kinds
from bayesmpc.learning.gp import ExactGP
from bayesmpc.learning.multi_output import IndependentOutputs


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    X = np.linspace(0.0, 1.0, 12)[:, None]
    fit = lambda y: ExactGP(n_restarts=0).fit(X, y)  # noqa: E731
    bundle = IndependentOutputs([fit(X[:, 0] ** 2), fit(-X[:, 0])], ["a", "b"], feature_names=["x"])
    bundle.save(root / "gp")
    return root


def _files(root):
    folder = root / "gp"
    return {"gp": {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}}


def test_directory_and_files_give_the_same_models(model_dir):
    assert present_kinds(model_dir) == ("gp",)
    from_dir = load_models(model_dir, features=["x"], outputs=["a", "b"])
    from_files = load_models(_files(model_dir))
    assert list(from_dir) == list(from_files) == ["gp"]
    x = np.array([[0.3]])
    np.testing.assert_array_equal(from_dir["gp"].predict(x)[0], from_files["gp"].predict(x)[0])


def test_no_model_is_an_empty_dict(tmp_path):
    assert load_models(tmp_path) == {}


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"kinds": ["bnn"]}, MissingInputError, "no trained bnn model"),
        ({"kinds": ["svm"]}, ValueError, "unknown model kind 'svm'"),
        ({"features": ["y"]}, ArtifactError, r"features \['x'\]"),
        ({"outputs": ["a"]}, ArtifactError, r"predicts outputs \['a', 'b'\], expected \['a'\]"),
    ],
)
def test_what_the_caller_expects_is_checked(model_dir, kwargs, error, match):
    with pytest.raises(error, match=match):
        load_models(model_dir, **kwargs)


@pytest.mark.parametrize(
    ("files", "error", "match"),
    [
        ({"gp": {"../evil.json": b"{}"}}, ArtifactError, "must be relative"),
        ({"gp": {"/etc/evil.json": b"{}"}}, ArtifactError, "must be relative"),
        ({"../gp": {"model.json": b"{}"}}, ValueError, "unknown model kind"),
        ({"gp": {"model.json": b"{}"}}, ArtifactError, "model.json"),
    ],
)
def test_bad_files_are_refused(files, error, match):
    with pytest.raises(error, match=match):
        load_models(files)


def test_a_missing_directory_is_named(tmp_path):
    with pytest.raises(NotADirectoryError, match="absent does not exist"):
        load_models(tmp_path / "absent")
