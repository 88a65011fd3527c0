"""Suite-wide fixtures."""

import os

import pytest
from threadpoolctl import threadpool_limits


@pytest.fixture(autouse=True, scope="session")
def _private_temp_root(tmp_path_factory):
    """Commands run in-process keep their temporary files out of the user's cache folder."""
    old = os.environ.get("BAYESMPC_TMP")
    os.environ["BAYESMPC_TMP"] = str(tmp_path_factory.mktemp("bayesmpc-tmp"))
    yield
    if old is None:
        os.environ.pop("BAYESMPC_TMP", None)
    else:
        os.environ["BAYESMPC_TMP"] = old


@pytest.fixture(autouse=True, scope="session")
def _single_threaded_blas():
    """One BLAS thread: on a loaded 2-core machine multi-threaded BLAS slows small GP fits
    by 10x or more, and results do not depend on it."""
    with threadpool_limits(limits=1):
        yield


@pytest.fixture(scope="module")
def cluster():
    """An existing Dask cluster of 2 worker processes, reached by its scheduler address
    like a remote one (one per test module)."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as local:
        yield local
