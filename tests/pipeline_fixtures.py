"""Session fixtures for the pipeline tests: reference stores of the tiny synthetic city (realistic metadata, from the
shared ``tiny_dir``) and of a tiny ``easy`` city (exact metadata). Import them in a test module to use them."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_store(tiny_dir, tmp_path_factory):
    """(city folder, store folder, precompute report) of the tiny realistic city, precomputed with 2 processes."""
    from peng_geo.references.precompute import precompute
    store = tmp_path_factory.mktemp("refstore") / "tiny"
    report = precompute(tiny_dir, store, workers=2, progress=False)
    return tiny_dir, store, report


@pytest.fixture(scope="session")
def easy_store(tmp_path_factory):
    """(city folder, store folder) of a tiny city with exact reference metadata (difficulty easy)."""
    from peng_geo.references.precompute import precompute
    from peng_geo.references.store import PriorOptions, StoreConfig
    from peng_geo.synth import generate_city
    city = tmp_path_factory.mktemp("synth-easy") / "tiny-easy"
    generate_city(city, preset="tiny", seed=0, difficulty_name="easy", workers=2, progress=False)
    store = city.parent / "refstore"
    exact = StoreConfig(priors=PriorOptions(gnss_sigma_m=0.0, yaw_sigma_deg=0.0))   # the metadata is exact
    precompute(city, store, exact, workers=2, progress=False)
    return city, store
