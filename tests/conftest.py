"""Shared fixtures. Real data is read from a data root (env PENG_GEO_DATA, default ../shared/data); tests that need
it skip, saying why, when it is absent."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# The cities and stores every module shares, made once per session (read only). They are imported here and nowhere
# else: a session fixture imported into several test modules is registered once per module, and made again in each.
from pipeline_fixtures import easy_store, tiny_store  # noqa: F401
from synth_fixtures import drive_dir, photo_dir, tiny_dir, tiny_model, tiny_plan  # noqa: F401

REPO_ROOT = Path(__file__).resolve().parents[1]

# Every pipeline the tests build, in this process and in the CLI subprocesses they start, is strict: a bug inside
# stage 1 or 2 raises (and fails its test) instead of becoming a failed result that looks like a hard query
# (peng_geo.errors.STRICT_ENV). A test of the non-strict batch passes strict=False itself.
os.environ.setdefault("PENG_GEO_STRICT", "1")


def _data_root() -> Path:
    return Path(os.environ.get("PENG_GEO_DATA", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The real-data root; skips the test when it does not exist."""
    root = _data_root()
    if not root.is_dir():
        pytest.skip(f"real data root {root} is absent (set PENG_GEO_DATA to the folder holding shared/data)")
    return root


# Hypothesis profiles. "ci" is derandomised (examples derived from each test's source, not a random seed) and keeps no
# example database, so every run on every machine tries the same examples: a property test cannot fail CI at random,
# and a failure reproduces exactly. It is loaded always, not only when $CI is set, because .ci/run does not set CI and
# a random failure on a developer's machine is as misleading as one in CI. Per-test @settings (max_examples,
# deadline) still apply on top of the profile. To hunt for new counterexamples, opt in to random search:
# HYPOTHESIS_PROFILE=explore python -m pytest tests/test_solvers_synthetic.py (then pin what it finds as a test).
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, database=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
