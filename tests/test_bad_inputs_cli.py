"""The bad-input catalogue, continued: dask scheduler addresses, two writers on one output, exit codes, limits.

The rows reuse :mod:`test_bad_inputs`' machinery (``Case``, the ``world`` inputs, ``run_peng_geo``, ``_snapshot``) and
assert the same contract: the exit code, exactly one ``peng-geo: error:`` line on stderr naming the row's
``mentions``, no file created or changed, no internal-error traceback file. Scheduler rows also assert an answer
within 15 s (a listener that accepts and never answers used to hang ``precompute`` forever). Extra placeholders:
``{silent}`` (a TCP listener that accepts and never answers), ``{refused}`` (a port nothing listens on), ``{http}``
(a listener that answers every connection with an HTTP error), ``{frame}`` (one that sends a dask-like frame of
zeros).
"""
from __future__ import annotations

import argparse
import os
import shlex
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from peng_geo.locks import LOCK_NAME, LockedError, exclusive_lock, is_locked
from test_bad_inputs import Case, _snapshot, run_peng_geo, world  # noqa: F401  (world: the shared fixture)

REPO = Path(__file__).resolve().parents[1]
#: The issue's bound on every scheduler failure; the implementation answers in ~6 s at worst (5 s handshake timeout).
ANSWER_WITHIN_S = 15.0


# ---------------------------------------------------------------------------------------------------- fake peers
class _Listener:
    """A TCP listener on 127.0.0.1 in a daemon thread: ``mode`` "silent" accepts and never answers, "http" answers
    every connection with an HTTP 400 and closes it, "frame" sends what looks like a dask frame but is not one."""

    def __init__(self, mode: str) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.mode, self.conns = mode, []
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)          # kept open (silent) until close()
            if self.mode == "frame":         # a plausible dask frame length, then bytes that are no dask message
                conn.sendall(struct.pack("<Q", 64) + b"\x00" * 64)
            if self.mode == "http":
                try:
                    conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
                    conn.close()
                except OSError:
                    pass

    def close(self) -> None:
        self.sock.close()
        for c in self.conns:
            c.close()


def _free_port() -> int:
    """A port nothing listens on (bound, then closed: connecting is refused)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture(scope="module")
def peers():
    listeners = {mode: _Listener(mode) for mode in ("silent", "http", "frame")}
    yield {**{mode: f"tcp://127.0.0.1:{li.port}" for mode, li in listeners.items()},
           "refused": f"tcp://127.0.0.1:{_free_port()}"}
    for li in listeners.values():
        li.close()


# ---------------------------------------------------------------------------------------------------- the catalogue
_REFINE = "refine {root} --out {new} --no-heading-check"
CASES: list[Case] = [
    # ------------------------------------------------------------------ --scheduler: malformed, refused, silent, not dask
    Case("precompute-scheduler-not-a-url", "precompute {root} --scheduler 'not a url'",
         ("--scheduler", "'not a url'", "tcp://HOST:PORT")),
    Case("precompute-scheduler-no-port", "precompute {root} --scheduler tcp://127.0.0.1",
         ("--scheduler", "no port number")),
    Case("precompute-scheduler-unknown-scheme", "precompute {root} --scheduler http://127.0.0.1:8786",
         ("--scheduler", "unknown scheme 'http://'")),
    Case("precompute-scheduler-bad-port", "precompute {root} --scheduler tcp://127.0.0.1:99999",
         ("--scheduler", "99999")),
    Case("precompute-scheduler-refused", "precompute {root} --scheduler {refused}",
         ("no dask scheduler answers at tcp://127.0.0.1:", "connection refused", "dask scheduler",
          "--scheduler local")),
    Case("precompute-scheduler-silent", "precompute {root} --scheduler {silent}",
         ("accepted the connection but sent no dask handshake", "not a dask scheduler", "--scheduler local")),
    Case("precompute-scheduler-http", "precompute {root} --scheduler {http}",
         ("is not a dask scheduler", "HTTP/1.1")),
    Case("precompute-scheduler-not-dask-frames", "precompute {root} --scheduler {frame}",
         ("answered, but not as a dask scheduler",)),
    Case("precompute-scheduler-unknown-host", "precompute {root} --scheduler tcp://no-such-host.invalid:8786",
         ("no-such-host.invalid", "unknown host")),
    Case("refine-scheduler-not-a-url", f"{_REFINE} --scheduler 'not a url'", ("--scheduler", "'not a url'")),
    Case("refine-scheduler-refused", f"{_REFINE} --scheduler {{refused}}",
         ("no dask scheduler answers", "--scheduler local")),
    Case("refine-scheduler-silent", f"{_REFINE} --scheduler {{silent}}", ("no dask handshake",)),
    # ------------------------------------------------------------------ limits: refused up front, nothing written
    Case("precompute-size-huge", "precompute {root} --size 100000 100000", ("--size", "'100000'", "4096")),
    Case("precompute-size-one-huge", "precompute {root} --size 640 5000", ("--size", "'5000'")),
    Case("train-crossview-image-size-huge", "train-crossview --data {dir} --out {new} --image-size 100000",
         ("--image-size", "'100000'", "1024")),
    Case("train-crossview-device-unknown", "train-crossview --data {dir} --out {new} --device tpu9",
         ("--device", "'tpu9'", "cuda:N")),
    Case("train-crossview-resume-nothing-saved", "train-crossview --data {dir} --out {case} --resume",
         ("--resume", "train_state.pt", "leave out --resume")),
    Case("train-crossview-resume-eval-only",
         "train-crossview --data {dir} --out {new} --eval-only --weights {file} --resume", ("--resume", "--eval-only")),
    Case("localise-second-image-missing", "localise {root} {file} {root}/nope.jpg --out {new}.geojson",
         ("IMAGE", "nope.jpg", "not found")),
    # ------------------------------------------------------------------ evaluate: back ends checked before any city
    Case("evaluate-crossview-without-weights", "evaluate {root} --backends crossview --out {new}",
         ("--backends", "--crossview-weights")),
    Case("evaluate-unknown-backend", "evaluate {root} --backends oracle nope --out {new}", ("--backends", "'nope'")),
    Case("evaluate-backend-twice", "evaluate {root} --backends oracle oracle --out {new}",
         ("--backends", "'oracle' twice")),
]


def _argv(case: Case, world: dict, peers: dict, case_dir: Path) -> list[str]:
    return shlex.split(case.argv.format(**{k: str(v) for k, v in {**world, **peers}.items()}, case=case_dir))


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert lines[0].startswith("peng-geo") and ": error: " in lines[0] and "Traceback" not in err
    return lines[0]


@pytest.fixture
def tracebacks(tmp_path, monkeypatch) -> Path:
    monkeypatch.delenv("PENG_GEO_DEBUG", raising=False)
    # 2 s per connection step instead of 5: the silent-listener rows then cost ~3 s each; the default is exercised
    # (and timed) by test_scheduler_checks_answer_in_bounded_time_as_a_subprocess.
    monkeypatch.setenv("PENG_GEO_SCHEDULER_TIMEOUT", "2")
    folder = tmp_path / "tracebacks"
    folder.mkdir()
    monkeypatch.setenv("PENG_GEO_TRACEBACK_DIR", str(folder))
    return folder


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_cli(case: Case, world, peers, tmp_path, capsys, tracebacks):
    case_dir = tmp_path / "case"
    case_dir.mkdir()
    if case.setup is not None:
        case.setup(case_dir)
    argv = _argv(case, world, peers, case_dir)
    before = _snapshot(world["root"], case_dir)
    start = time.perf_counter()
    code = run_peng_geo(argv)
    elapsed = time.perf_counter() - start
    out, err = capsys.readouterr()
    assert code == case.code, f"exit code {code}, stderr:\n{err}"
    line = _one_error_line(err)
    for needle in case.mentions:
        assert needle in line, f"{needle!r} not named in: {line}"
    assert elapsed < ANSWER_WITHIN_S, f"answered after {elapsed:.1f} s"
    assert _snapshot(world["root"], case_dir) == before, "files were created, changed or removed"
    assert not list(tracebacks.iterdir()), "an internal error was reported"


def test_catalogue_ids_unique_and_apart_from_the_first_catalogue():
    from test_bad_inputs import CASES as FIRST
    ids = [c.id for c in CASES]
    assert len(set(ids)) == len(ids) and not set(ids) & {c.id for c in FIRST}


# ---------------------------------------------------------------------------------------------------- scheduler API
def test_scheduler_checks_answer_in_bounded_time_as_a_subprocess(world, peers, tmp_path):
    """The console script itself (fresh interpreter, imports included) against the silent listener: the worst case."""
    before = _snapshot(world["root"])
    start = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "peng_geo", "precompute", str(world["root"]), "--scheduler",
                        peers["silent"]], capture_output=True, text=True, timeout=60, cwd=REPO,
                       env={**os.environ, "PENG_GEO_TRACEBACK_DIR": str(tmp_path)})
    elapsed = time.perf_counter() - start
    assert r.returncode == 2, r.stderr
    assert "no dask handshake" in _one_error_line(r.stderr)
    assert elapsed < ANSWER_WITHIN_S, f"answered after {elapsed:.1f} s"
    assert _snapshot(world["root"]) == before


def test_scheduler_timeout_is_configurable(peers, monkeypatch):
    from peng_geo.scheduler import SchedulerError, check_scheduler
    monkeypatch.setenv("PENG_GEO_SCHEDULER_TIMEOUT", "1")
    start = time.perf_counter()
    with pytest.raises(SchedulerError, match="within 1 s"):
        check_scheduler(peers["silent"])
    assert time.perf_counter() - start < 4.0


def test_a_real_dask_scheduler_passes_the_checks_and_runs_tasks():
    """The probes must not refuse dask itself: a scheduler (no workers: cheap) is checked and connected to."""
    distributed = pytest.importorskip("distributed")
    from peng_geo.scheduler import check_scheduler, connect_scheduler

    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tcp", dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        start = time.perf_counter()
        assert check_scheduler(address) == address
        assert check_scheduler(address.removeprefix("tcp://")) == address    # HOST:PORT means tcp, as in dask
        client = connect_scheduler(address)
        try:
            assert client.scheduler_info()["type"] == "Scheduler"
        finally:
            client.close()
        assert time.perf_counter() - start < ANSWER_WITHIN_S


def test_scheduler_checks_work_without_dask_installed(peers, monkeypatch):
    """Validation and the TCP probe need no dask; reaching a peer that might be dask says what to install."""
    from peng_geo.scheduler import SchedulerError, check_scheduler
    from peng_geo.errors import UsageError
    monkeypatch.setitem(sys.modules, "distributed", None)        # `import distributed` raises ImportError
    monkeypatch.setenv("PENG_GEO_SCHEDULER_TIMEOUT", "1")
    with pytest.raises(UsageError, match="not a dask scheduler address"):
        check_scheduler("not a url")
    with pytest.raises(SchedulerError, match="connection refused"):
        check_scheduler(peers["refused"])
    with pytest.raises(SchedulerError, match="sent no dask handshake"):      # told from its silence alone
        check_scheduler(peers["silent"])
    with pytest.raises(SchedulerError, match=r"dask.distributed, which is not installed.*\[dask\]"):
        check_scheduler(peers["frame"])                                     # might be dask: needs dask to tell


# ---------------------------------------------------------------------------------------------------- locks
_HOLD = ("import sys, time; from peng_geo.locks import exclusive_lock\n"
         "with exclusive_lock(sys.argv[1], 'test'):\n"
         "    print('held', flush=True); time.sleep(120)\n")


def _hold_in_subprocess(folder: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(folder)], stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert p.stdout.readline().strip() == "held"
    return p


def test_lock_refuses_a_second_writer_names_the_pid_and_a_killed_holder_does_not_block(tmp_path):
    folder = tmp_path / "store"
    holder = _hold_in_subprocess(folder)
    try:
        assert is_locked(folder) == holder.pid
        with pytest.raises(LockedError, match=rf"being written by another peng-geo process \(pid {holder.pid}\)"):
            with exclusive_lock(folder, "the reference store", flag="--store"):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)      # the worst end: no cleanup runs
        holder.wait()
    assert (folder / LOCK_NAME).is_file()       # the stale file stays...
    assert is_locked(folder) is None            # ...and blocks nobody
    with exclusive_lock(folder, "the reference store"):
        assert is_locked(folder) == os.getpid()


def test_lock_undoes_the_folders_it_made_when_the_block_fails(tmp_path):
    target = tmp_path / "a" / "b"
    with pytest.raises(RuntimeError):
        with exclusive_lock(target, "x"):
            raise RuntimeError("failed before writing anything")
    assert not (tmp_path / "a").exists()
    with exclusive_lock(target, "x"):           # success keeps the folder (and the lock file)
        (target / "result.txt").write_text("done")
    assert (target / "result.txt").is_file() and (target / LOCK_NAME).is_file()


def test_precompute_refuses_a_store_another_process_writes(world, tmp_path, capsys, tracebacks):
    from peng_geo.references.store import ReferenceStore
    store = tmp_path / "store"
    ReferenceStore.create(world["root"], store)          # an existing store (store.json), as after a first start
    with exclusive_lock(store, "the reference store"):   # held here: a second flock on another open file conflicts
        before = _snapshot(world["root"], store)
        code = run_peng_geo(["precompute", str(world["root"]), "--store", str(store), "--quiet"])
    line = _one_error_line(capsys.readouterr().err)
    assert code == 2
    for needle in (str(store), "being written by another peng-geo process", f"pid {os.getpid()}",
                   "choose another --store"):
        assert needle in line
    assert _snapshot(world["root"], store) == before and not list(tracebacks.iterdir())


def test_evaluate_refuses_an_out_another_process_writes(world, tmp_path, capsys, monkeypatch, tracebacks):
    import peng_geo.commands.evaluate as cmd
    monkeypatch.setattr(cmd, "_check_cities", lambda args, photo: None)    # no synthetic city needed to reach the lock
    monkeypatch.setattr(cmd, "_run_synth", lambda args: pytest.fail("evaluated despite the lock"))
    out = tmp_path / "out"
    with exclusive_lock(out, "the evaluation output"):
        code = run_peng_geo(["evaluate", str(world["root"]), "--out", str(out)])
    line = _one_error_line(capsys.readouterr().err)
    assert code == 2 and "being written by another peng-geo process" in line and "--out" in line


def test_evaluate_runs_locks_its_results_folder(tmp_path):
    from peng_geo.evaluate import evaluate_runs
    with exclusive_lock(tmp_path, "held"):
        with pytest.raises(LockedError, match="evaluation results"):
            evaluate_runs(tmp_path, [("oracle", "oracle", {"retrieval": "oracle"})], [], tmp_path)


# ---------------------------------------------------------------------------------------------------- evaluate inputs
def test_evaluate_checks_every_city_before_evaluating_the_first(world, tmp_path, capsys, monkeypatch, tracebacks):
    """``evaluate A B``: B (not a synthetic city) is refused before A's queries are localised."""
    import peng_geo.evaluate
    import peng_geo.references.store as store_mod
    import peng_geo.synth
    good, bad = tmp_path / "good", world["dir"]
    good.mkdir()
    real_load = peng_geo.synth.load_synth_city
    monkeypatch.setattr(peng_geo.synth, "load_synth_city",
                        lambda d: object() if Path(d) == good else real_load(d))
    monkeypatch.setattr(store_mod.ReferenceStore, "open", classmethod(lambda cls, city, root=None, **kw: None))
    monkeypatch.setattr(peng_geo.evaluate, "evaluate_runs", lambda *a, **k: pytest.fail("evaluated a city first"))
    code = run_peng_geo(["evaluate", str(good), str(bad), "--out", str(tmp_path / "out")])
    line = _one_error_line(capsys.readouterr().err)
    assert code == 2 and "empty_dir" in line and "manifest.json" in line
    assert not (tmp_path / "out").exists()


def test_evaluate_crossview_backend_uses_the_weights_given(tmp_path):
    """``--backends crossview --crossview-weights X``: one crossview run, on X (it used to run without X, and the
    run on X then found the first run's records and added nothing)."""
    from peng_geo.cli import build_parser
    from peng_geo.commands.evaluate import _runs
    weights = tmp_path / "cv.safetensors"
    args = build_parser().parse_args(["evaluate", str(tmp_path), "--out", str(tmp_path / "o"), "--backends",
                                      "oracle", "crossview", "--crossview-weights", str(weights)])
    runs = _runs(args)
    assert [r[0] for r in runs] == ["oracle", "crossview"]
    assert runs[1][2]["retrieval_config"]["weights"] == str(weights)
    args.backends = ["oracle"]                               # weights alone still add the crossview row
    assert [r[0] for r in _runs(args)] == ["oracle", "crossview"]


# ---------------------------------------------------------------------------------------------------- exit codes
def test_precompute_with_failed_tasks_exits_3_after_writing_the_rest(world, capsys, monkeypatch):
    import peng_geo.references.precompute as pre
    from peng_geo.cli import EXIT_PARTIAL
    report = {"views": 8, "nodes": 3, "edges": 2, "computed": {"nodes": 3, "edges": 2},
              "failures": {"nodes": {"1": "ImageError: corrupt"}, "edges": {}},
              "timings": {"total_s": 1.0, "views_s": 0.5, "edges_s": 0.2, "edge_priors_s": 0.2, "index_s": 0.1}}
    monkeypatch.setattr(pre, "precompute", lambda *a, **k: report)
    assert EXIT_PARTIAL == 3
    assert run_peng_geo(["precompute", str(world["root"]), "--quiet"]) == 3
    captured = capsys.readouterr()
    assert 'failed: {"nodes": 1}' in captured.out and "internal error" not in captured.err
    report["failures"]["nodes"] = {}
    assert run_peng_geo(["precompute", str(world["root"]), "--quiet"]) == 0


def test_crop_size_limit_is_one_number_in_cli_and_library(world, tmp_path):
    import peng_geo.commands.precompute as cmd
    import peng_geo.references.precompute as pre
    from peng_geo.errors import UsageError
    from peng_geo.references.store import StoreConfig
    from peng_geo.references.views import ViewOptions
    assert cmd.MAX_CROP_SIDE == pre.MAX_CROP_SIDE
    with pytest.raises(UsageError, match="size must be two integers"):
        pre.precompute(world["root"], tmp_path / "s", StoreConfig(views=ViewOptions(size=(100000, 100000))))
    assert not (tmp_path / "s").exists()


def _closed_pipe_run(*argv: str) -> tuple[int, str]:
    """Run the console script with stdout a pipe whose reader has already gone (`| head` that exited)."""
    p = subprocess.Popen([sys.executable, "-m", "peng_geo", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         cwd=REPO)
    p.stdout.close()
    err = p.stderr.read().decode()
    p.stderr.close()
    return p.wait(timeout=60), err


def test_a_closed_output_pipe_is_a_quiet_exit_141(world):
    from peng_geo.cli import EXIT_BROKEN_PIPE
    code, err = _closed_pipe_run("graph", "stats", str(world["graph"]))
    assert (code, err) == (EXIT_BROKEN_PIPE, "") and EXIT_BROKEN_PIPE == 141
    code, err = _closed_pipe_run("--help")               # argparse's help: no traceback, no "Exception ignored"
    assert err == "" and code in (0, EXIT_BROKEN_PIPE)


def test_pipe_into_head_through_a_shell(world):
    r = subprocess.run(["bash", "-c", f"set -o pipefail; {shlex.quote(sys.executable)} -m peng_geo graph stats "
                        f"{shlex.quote(str(world['graph']))} | head -1"], capture_output=True, text=True, cwd=REPO,
                       timeout=60)
    assert r.stdout.count("\n") == 1 and r.stderr == "" and r.returncode in (0, 141)


def test_a_broken_pipe_that_is_not_stdout_stays_an_internal_error(capsys, tmp_path, monkeypatch):
    """A BrokenPipeError from some other pipe (a worker's, a socket) is a real failure, not a closed `| head`."""
    from peng_geo.cli import EXIT_INTERNAL, run
    monkeypatch.setenv("PENG_GEO_TRACEBACK_DIR", str(tmp_path))

    def command(args: argparse.Namespace) -> int:
        raise BrokenPipeError(32, "Broken pipe")
    assert run(command, argparse.Namespace()) == EXIT_INTERNAL
    assert "internal error: BrokenPipeError" in capsys.readouterr().err
