"""Narrow failure semantics: our errors are one family apart from Python's, and a bug is never mistaken for a hard query.

* Every class in :mod:`peng_geo.errors` is ours alone: none is a ``ValueError`` (so ``except ValueError`` cannot catch
  our errors, and ``except PengGeoError`` cannot catch numpy's), none shadows a builtin, and no other module of
  ``peng_geo`` defines an exception class of its own.
* In a batch, an unexpected exception planted in stage 2 (a ``ZeroDivisionError``, numpy's ``LinAlgError``, which IS a
  ``ValueError``) is a failed result naming its type with its traceback, the other queries are still localised, and
  ``strict=True`` raises it; an expected error planted at the same place is a plain failed result, strict or not.
* The CLI still prints one line and exits 2 for our errors, and exits 1 ("internal error") for a ``ValueError``.
"""
from __future__ import annotations

import argparse
import ast
import builtins
import json
from pathlib import Path

import numpy as np
import pytest

import peng_geo.errors as errors
import peng_geo.pipeline as pipeline
from peng_geo import cli
from peng_geo.evaluate import evaluate_queries, synth_queries
from peng_geo.localise.config import PipelineConfig
from peng_geo.pipeline import PEnG
from peng_geo.synth import load_synth_city

PACKAGE = Path(pipeline.__file__).resolve().parent
ERROR_CLASSES = [getattr(errors, n) for n in errors.__all__ if isinstance(getattr(errors, n), type)]
#: The bases a class must not extend outside errors.py: a built-in exception or one of ours.
EXCEPTION_BASES = {n for n in dir(builtins) if isinstance(getattr(builtins, n), type)
                   and issubclass(getattr(builtins, n), BaseException)} | set(errors.__all__)


# ---------------------------------------------------------------------------------------------------- the family
@pytest.mark.parametrize("cls", ERROR_CLASSES, ids=lambda c: c.__name__)
def test_no_error_class_is_a_value_error_or_shadows_a_builtin(cls):
    assert not issubclass(cls, ValueError)
    assert issubclass(cls, errors.EXPECTED_ERRORS)
    assert not hasattr(builtins, cls.__name__)           # e.g. the old references.views.ReferenceError


def test_every_exception_class_of_peng_geo_is_defined_in_errors_py():
    """Parsed, not imported: a class extending a built-in exception or one of ours anywhere but errors.py fails."""
    stray = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "errors.py" and path.parent == PACKAGE:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef):
                bases = {b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in node.bases}
                if bases & EXCEPTION_BASES:
                    stray.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name}")
    assert not stray, f"exception classes outside peng_geo/errors.py: {stray}"


def test_a_bad_mode_argument_is_a_usage_error_naming_it(tmp_path):
    """A mode string the API does not know is the caller's mistake (ours: exit 2 on the CLI), not a bug's ValueError;
    it is refused before the file is read."""
    from peng_geo.graph.panos import read_links
    from peng_geo.query_metadata import read_queries
    with pytest.raises(errors.UsageError, match="^on_dangling must be 'error' or 'drop', got 'keep'$"):
        read_links(tmp_path / "links.txt", {}, on_dangling="keep")
    with pytest.raises(errors.UsageError, match="^on_bad_image must be 'error' or 'keep', got 'skip'$"):
        read_queries(tmp_path / "queries.csv", on_bad_image="skip")


# ------------------------------------------------------------------------------------- corrupt files, still named
# These handlers catch a library's ValueError (json, h5py) and used to catch our errors through it too; now that ours
# are not ValueErrors they name them, so a corrupt file is still reported with the file's name, not as a bare error.
def test_an_edge_prior_file_with_a_pose_of_the_wrong_shape_names_the_file(tmp_path):
    import h5py

    from peng_geo.references.edge_prior import read_edge_prior
    path = tmp_path / "edge-0.h5"
    with h5py.File(path, "w") as h:                      # what a torn write or a foreign file may hold
        g = h.create_group("poses")
        g["names"], g["R"], g["t"] = [b"v0"], np.zeros((1, 2, 2)), np.zeros((1, 3))
    with pytest.raises(errors.ReferenceStoreError, match=f"edge prior file {path} is unreadable.*SolverInputError"):
        read_edge_prior(path, 0)


def test_a_checkpoint_whose_metadata_names_an_unknown_architecture_names_the_file(tmp_path):
    import torch
    from safetensors.torch import save_file

    from peng_geo.crossview.checkpoint import META_KEY, load_model
    path = tmp_path / "model.safetensors"
    save_file({"w": torch.zeros(1)}, str(path), metadata={META_KEY: json.dumps({"spec": {"arch": "no-such-arch"}})})
    with pytest.raises(errors.CrossViewError, match=f"weights file {path}: unreadable .*no-such-arch"):
        load_model(path)


def test_a_synthetic_manifest_with_a_pose_of_the_wrong_shape_names_the_file(tiny_dir, tmp_path):
    import shutil
    for name in ("graph.json", "manifest.json"):
        shutil.copy(tiny_dir / name, tmp_path / name)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["queries"][0]["R"] = [[1.0, 0.0], [0.0, 1.0]]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(errors.SynthError, match="manifest.json: malformed entry .SolverInputError"):
        load_synth_city(tmp_path)


# ---------------------------------------------------------------------------------------------------- the batch
@pytest.fixture(scope="module")
def three_queries(tiny_store):
    city_dir, store, _ = tiny_store
    return city_dir, store, synth_queries(load_synth_city(city_dir), limit=3)


def _plant(monkeypatch, victim: str, exc: BaseException) -> None:
    """Make stage 2 raise ``exc`` for the query ``victim`` only (at the pipeline's call of localise_on_edge)."""
    real = pipeline.localise_on_edge

    def planted(ctx, edge, direction, *args, **kwargs):
        if ctx.query.id == victim:
            raise exc
        return real(ctx, edge, direction, *args, **kwargs)

    monkeypatch.setattr(pipeline, "localise_on_edge", planted)


@pytest.mark.parametrize("exc", [ZeroDivisionError("float division by zero"),
                                 np.linalg.LinAlgError("Singular matrix")], ids=lambda e: type(e).__name__)
def test_a_bug_in_one_query_is_a_failed_result_with_its_traceback_and_the_batch_goes_on(three_queries, monkeypatch,
                                                                                        exc):
    city_dir, store, queries = three_queries
    victim = queries[1].id
    peng = PEnG(city_dir, PipelineConfig(retrieval="oracle"), store_dir=store, strict=False)
    clean = {q.id: peng.localise_query(q) for q in queries if q.id != victim}     # before the bug is planted
    _plant(monkeypatch, victim, exc)
    fixes = {f.query_id: f for f in peng.localise_batch(queries)}
    assert list(fixes) == [q.id for q in queries]
    bad = fixes.pop(victim)
    name = type(exc).__name__
    assert not bad.success and bad.reason == f"internal error: {name}: {exc}"
    # the traceback is the planted raise's: its type, its message and the frame that raised it
    assert bad.error_traceback.splitlines()[-1].endswith(f"{name}: {exc}")   # numpy's is "numpy.linalg.LinAlgError"
    assert "in planted" in bad.error_traceback and "Traceback (most recent call last)" in bad.error_traceback
    assert bad.to_dict()["error_traceback"] == bad.error_traceback
    for qid, fix in fixes.items():                      # the others: the very fixes they get without the bug
        assert fix.success and fix.error_traceback == "" and fix.to_dict()["error_traceback"] is None
        assert np.array_equal(fix.position, clean[qid].position) and np.array_equal(fix.pose.R, clean[qid].pose.R)


def test_strict_raises_the_bug_itself(three_queries, monkeypatch):
    city_dir, store, queries = three_queries
    _plant(monkeypatch, queries[0].id, ZeroDivisionError("planted"))
    peng = PEnG(city_dir, PipelineConfig(retrieval="oracle"), store_dir=store, strict=True)
    with pytest.raises(ZeroDivisionError, match="planted"):
        list(peng.localise_batch(queries))
    with pytest.raises(ZeroDivisionError, match="planted"):
        q = queries[0]
        peng.localise(q.image, heading=q.heading_deg, camera=q.camera, query_id=q.id, truth=q.truth)


def test_an_expected_error_is_a_plain_failed_result_even_when_strict(three_queries, monkeypatch):
    city_dir, store, queries = three_queries
    _plant(monkeypatch, queries[0].id, errors.GraphError("edge 3 has no reference pair"))
    peng = PEnG(city_dir, PipelineConfig(retrieval="oracle"), store_dir=store, strict=True)
    fix = peng.localise_query(queries[0])
    assert not fix.success and fix.reason == "GraphError: edge 3 has no reference pair" and fix.error_traceback == ""


def test_the_test_suite_runs_strict_and_the_environment_sets_the_default(three_queries, monkeypatch):
    city_dir, store, _ = three_queries
    assert PEnG(city_dir, PipelineConfig(retrieval="oracle"), store_dir=store).strict   # tests/conftest.py
    for value, strict in (("0", False), ("", False), ("1", True), ("yes", True)):
        monkeypatch.setenv(errors.STRICT_ENV, value)
        assert errors.strict_from_env() is strict


def test_evaluate_records_keep_the_traceback(three_queries, monkeypatch, tmp_path):
    city_dir, store, queries = three_queries
    _plant(monkeypatch, queries[2].id, ZeroDivisionError("planted"))
    peng = PEnG(city_dir, PipelineConfig(retrieval="oracle"), store_dir=store, strict=False)
    records = evaluate_queries(peng, queries, tmp_path / "oracle.jsonl")
    on_disk = [json.loads(line) for line in (tmp_path / "oracle.jsonl").read_text().splitlines()]
    assert on_disk == records and [r["success"] for r in records] == [True, True, False]
    assert records[2]["reason"] == "internal error: ZeroDivisionError: planted"
    assert records[2]["error_traceback"].splitlines()[-1] == "ZeroDivisionError: planted"
    assert "error_traceback" not in records[0]


# ---------------------------------------------------------------------------------------------------- the CLI
def test_cli_localise_reports_a_bug_per_query_and_strict_makes_it_an_internal_error(three_queries, monkeypatch,
                                                                                    tmp_path, capsys):
    city_dir, store, queries = three_queries
    images = [str(q.image) for q in queries[:2]]
    headings = [str(q.heading_deg) for q in queries[:2]]
    _plant(monkeypatch, images[1], ZeroDivisionError("planted"))       # the CLI names a query by its path
    hfov = np.degrees(2 * np.arctan(queries[0].camera.width / (2 * queries[0].camera.fx)))
    argv = ["localise", str(city_dir), *images, "--store", str(store), "--heading", *headings,
            "--fov", f"{hfov:.6f}", "--out", str(tmp_path / "fixes.geojson")]
    monkeypatch.setenv(errors.STRICT_ENV, "0")
    assert cli.main(argv) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1] == f"{images[1]}: failed: internal error: ZeroDivisionError: planted" and "failed" not in out[0]
    features = json.loads((tmp_path / "fixes.geojson").read_text())["features"]
    assert "error_traceback" not in features[0]["properties"]
    assert features[1]["properties"]["error_traceback"].splitlines()[-1] == "ZeroDivisionError: planted"
    monkeypatch.setenv(errors.STRICT_ENV, "1")
    monkeypatch.setenv("PENG_GEO_TRACEBACK_DIR", str(tmp_path))
    assert cli.main(argv) == cli.EXIT_INTERNAL
    err = capsys.readouterr().err.splitlines()
    assert err[-1].startswith("peng-geo: internal error: ZeroDivisionError: planted (a bug")


def _cli(func, capsys) -> tuple[int, list[str]]:
    code = cli.run(func, argparse.Namespace())
    return code, capsys.readouterr().err.splitlines()


@pytest.mark.parametrize("exc", [errors.QueryError("GnssFix.sigma_m must be positive metres, got -1"),
                                 errors.ReferenceStoreError("no reference store at x"),
                                 errors.SolverInputError("points3d must be (N, 3)"),
                                 errors.MatcherError("image q.png is corrupt")], ids=lambda e: type(e).__name__)
def test_cli_prints_one_line_and_exits_2_for_our_errors(capsys, exc):
    def command(_args):
        raise exc
    code, lines = _cli(command, capsys)
    assert code == cli.EXIT_USAGE and lines == [f"peng-geo: error: {exc}"]


def test_cli_calls_a_value_error_a_bug(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("PENG_GEO_TRACEBACK_DIR", str(tmp_path))

    def command(_args):
        np.linalg.inv(np.zeros((2, 2)))                 # numpy's LinAlgError, a ValueError
    code, lines = _cli(command, capsys)
    assert code == cli.EXIT_INTERNAL and len(lines) == 1
    assert lines[0].startswith("peng-geo: internal error: LinAlgError: Singular matrix (a bug")
    saved = list(tmp_path.iterdir())
    assert len(saved) == 1 and "np.linalg.inv" in saved[0].read_text()


# ---------------------------------------------------------------------------------------------- precompute tasks
def test_a_precompute_task_names_a_bug_as_internal_and_raises_it_when_strict(monkeypatch):
    """A node or edge task that fails on bad input reports the error; one that fails on a bug says "internal error"
    and where (so exit 3's report is not read as bad input), and under PENG_GEO_STRICT the bug is raised (the suite
    sees it). Both tasks go through the one rule."""
    import importlib

    from peng_geo.errors import ImageError, STRICT_ENV
    from peng_geo.references import priors
    precompute = importlib.import_module("peng_geo.references.precompute")   # (the package exports a function so named)

    monkeypatch.setenv(STRICT_ENV, "0")
    assert precompute.task_failure(ImageError("n7.jpg: corrupt")) == "ImageError: n7.jpg: corrupt"

    def buggy(*args):
        return 1 / 0

    from types import SimpleNamespace
    store = SimpleNamespace(edge_file=lambda edge: f"edges/{edge}.json")
    monkeypatch.setattr(precompute, "_worker_store", lambda city, root: (store, object()))
    monkeypatch.setattr(priors, "compute_edge_prior", buggy)
    monkeypatch.setattr(precompute, "compute_node", buggy)
    for task in (precompute.edge_task, precompute.node_task):
        kind, index, seconds, message = task("city", "store", 3)
        assert index == 3 and seconds >= 0
        assert message.startswith("internal error: ZeroDivisionError: division by zero (at test_failure_semantics.py:")
    monkeypatch.setenv(STRICT_ENV, "1")
    for task in (precompute.edge_task, precompute.node_task):
        with pytest.raises(ZeroDivisionError):
            task("city", "store", 3)
    assert precompute.task_failure(ImageError("bad")) == "ImageError: bad"      # expected errors stay results
