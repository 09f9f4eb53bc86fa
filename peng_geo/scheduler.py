"""Reaching a dask.distributed scheduler without hanging: ``--scheduler`` of ``precompute`` and ``refine``.

:func:`check_scheduler` validates the address (no network), then proves a dask scheduler answers there, every step
bounded by a timeout (:data:`SCHEDULER_TIMEOUT_S`, ``$PENG_GEO_SCHEDULER_TIMEOUT``):

1. a plain TCP connect: "connection refused", "unknown host", "no answer" (dask's own connect retries a refused port
   for 30 s and then reports a bare OSError);
2. (tcp://) the peer's first bytes: a dask scheduler sends its handshake at once, framed by an 8-byte length of a
   few hundred bytes; a peer silent for the timeout, an HTTP or SSH server, or a garbage sender is told here (what
   it sent is quoted);
3. a real dask handshake in a private event loop under ``asyncio.wait_for``: distributed's ``connect`` bounds the TCP
   connect but not the handshake read after it, so a listener that accepts and stays silent would hang a ``Client``
   forever.

Only then is a ``distributed.Client`` made (:func:`connect_scheduler`, its start bounded too). Every failure is one
line: :class:`SchedulerError` or, for a malformed address, ``UsageError`` naming ``--scheduler``. This module imports
nothing heavy (dask only when it is needed), so the CLI can check the address before loading the pipeline; steps 1-2
need no dask at all.
"""
from __future__ import annotations

import os
import socket
import struct
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any
from urllib.parse import urlsplit

from peng_geo.errors import SchedulerError, UsageError


#: Seconds allowed for each step of reaching a scheduler (TCP connect, dask handshake, client start); the environment
#: variable ``PENG_GEO_SCHEDULER_TIMEOUT`` overrides it (a scheduler across a slow link).
SCHEDULER_TIMEOUT_S = 5.0
#: Address schemes dask.distributed has comms for; ``HOST:PORT`` without one means tcp, as in dask.
SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx", "inproc")
#: A dask handshake is a few hundred bytes; a first "length" beyond this is some other protocol's text.
_MAX_HANDSHAKE_BYTES = 1 << 20
_HINT = "start one with `dask scheduler` or pass scheduler='local'"
_CLI_HINT = "start one with `dask scheduler` or use --scheduler local"


def scheduler_timeout(timeout_s: float | None = None) -> float:
    """``timeout_s``, else ``$PENG_GEO_SCHEDULER_TIMEOUT``, else :data:`SCHEDULER_TIMEOUT_S`."""
    if timeout_s is None:
        text = os.environ.get("PENG_GEO_SCHEDULER_TIMEOUT", "")
        try:
            timeout_s = float(text) if text else SCHEDULER_TIMEOUT_S
        except ValueError:
            raise UsageError(f"PENG_GEO_SCHEDULER_TIMEOUT must be seconds, got {text!r}") from None
    if isinstance(timeout_s, bool) or not (isinstance(timeout_s, (int, float)) and 0 < timeout_s < 3600):
        raise UsageError(f"the scheduler timeout must be seconds in (0, 3600), got {timeout_s!r}")
    return float(timeout_s)


def parse_scheduler(address: Any) -> tuple[str, str | None, int | None]:
    """Check a ``scheduler`` value without touching the network: returns (address with its scheme, host, port);
    host and port are None for "local" and inproc addresses. Raises UsageError naming --scheduler."""
    def bad(why: str) -> UsageError:
        return UsageError(f"{{name}} {address!r} is not a dask scheduler address ({why}): give 'local' or "
                          "tcp://HOST:PORT such as tcp://10.0.0.5:8786 (also tls://, ws://, wss://, ucx://, inproc://)",
                          argument="scheduler", flag="--scheduler")

    if not isinstance(address, str):
        raise bad(f"a {type(address).__name__}, not a string")
    if address == "local":
        return address, None, None
    if not address or address != address.strip() or any(c.isspace() for c in address):
        raise bad("empty or holds spaces")
    scheme, sep, loc = address.rpartition("://")
    scheme = scheme.lower() if sep else "tcp"
    if scheme not in SCHEDULER_SCHEMES:
        raise bad(f"unknown scheme {scheme + '://'!r}")
    if scheme == "inproc":
        if not loc:
            raise bad("inproc:// needs the in-process address")
        return f"inproc://{loc}", None, None
    try:
        parts = urlsplit(f"//{loc}")
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        raise bad(str(exc)) from None
    if parts.path or parts.query or parts.fragment or parts.username or parts.password:
        raise bad("only HOST:PORT may follow the scheme")
    if not host:
        raise bad("no host")
    if port is None:
        raise bad("no port number")
    if port == 0:
        raise bad("port 0")
    return f"{scheme}://{loc}", host, port


def check_scheduler(address: str | None, timeout_s: float | None = None) -> str | None:
    """Validate ``address`` and make sure a dask scheduler answers there, within ``timeout_s`` per step, before any
    work starts. Returns the address with its scheme (None and "local" pass through). Every failure is a
    :class:`SchedulerError` (or UsageError for a malformed address) of one line; nothing here can hang."""
    if address is None:
        return None
    full, host, port = parse_scheduler(address)
    timeout = scheduler_timeout(timeout_s)
    if host is not None:
        _tcp_probe(full, host, port, timeout, plain_tcp=full.startswith("tcp://"))
    _import_distributed()
    if host is not None:
        _handshake_probe(full, timeout)
    return full


def _import_distributed() -> None:
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise SchedulerError("a dask scheduler needs dask.distributed, which is not installed",
                             hint="pip install -e '.[dask]' or leave out scheduler",
                             cli_hint="pip install -e '.[dask]' or leave out --scheduler") from None


def _tcp_probe(address: str, host: str, port: int, timeout: float, *, plain_tcp: bool) -> None:
    """A plain TCP connect first: tells "nothing listens" and "no route" from a peer that answers, in bounded time
    (dask's own connect retries a refused port until its 30 s timeout and then reports an OSError).

    ``plain_tcp`` (a tcp:// address): also read the peer's first bytes. A dask scheduler writes its handshake as soon
    as it accepts (``distributed.comm.core.Listener.on_connection`` writes before it reads), framed by an 8-byte
    little-endian length of a few hundred bytes. So a peer silent for ``timeout`` is not a working dask scheduler,
    and one whose first bytes cannot be that frame (an HTTP or SSH greeting, garbage) is not dask at all; both are
    told here, without importing dask. (tls://, ws:// wrap the bytes in their own protocol: left to the handshake.)"""
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except ConnectionRefusedError:
        raise SchedulerError(f"no dask scheduler answers at {address} (connection refused)", hint=_HINT,
                             cli_hint=_CLI_HINT) from None
    except socket.gaierror as exc:
        raise SchedulerError(f"{address}: unknown host {host!r} ({exc.strerror or exc})", hint=_HINT,
                             cli_hint=_CLI_HINT) from None
    except (socket.timeout, TimeoutError):
        raise SchedulerError(f"no answer from {address} within {timeout:g} s (no such machine, or a firewall "
                             "drops the connection)", hint=_HINT, cli_hint=_CLI_HINT) from None
    except OSError as exc:
        raise SchedulerError(f"cannot reach {address}: {exc.strerror or exc}", hint=_HINT,
                             cli_hint=_CLI_HINT) from None
    if not plain_tcp:
        sock.close()
        return
    try:
        sock.settimeout(timeout)
        first = _recv_upto(sock, 8)
    except (socket.timeout, TimeoutError):
        first = None
    except OSError:
        first = b""
    finally:
        sock.close()
    if first is None:
        raise SchedulerError(f"{address} accepted the connection but sent no dask handshake within {timeout:g} s: it "
                             "is not a dask scheduler (or one too busy to answer)", hint=_HINT, cli_hint=_CLI_HINT)
    if len(first) < 8:
        said = f"sent only {first!r}" if first else "closed the connection at once"
    elif struct.unpack("<Q", first)[0] > _MAX_HANDSHAKE_BYTES:
        said = f"sent {first!r}..., which is no dask message"
    else:
        return
    raise SchedulerError(f"{address} is not a dask scheduler: it {said}", hint=_HINT, cli_hint=_CLI_HINT)


def _recv_upto(sock: socket.socket, n: int) -> bytes:
    """Up to ``n`` bytes: fewer only when the peer closes (or times out after sending some)."""
    data = b""
    while len(data) < n:
        try:
            chunk = sock.recv(n - len(data))
        except (socket.timeout, TimeoutError):
            if data:
                return data
            raise
        if not chunk:
            break
        data += chunk
    return data


def _in_thread(fn: Callable[[], Any], limit: float, what: str) -> Any:
    """``fn()`` in a daemon thread, given up after ``limit`` s: a peer that never answers can hold that thread but
    never the caller (nor the interpreter's exit). Exceptions of ``fn`` are re-raised here."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            box["error"] = exc

    thread = threading.Thread(target=target, name=f"peng-geo {what}", daemon=True)
    thread.start()
    thread.join(limit)
    if thread.is_alive():
        raise TimeoutError(what)
    if "error" in box:
        raise box["error"]
    return box.get("value")


def _handshake_probe(address: str, timeout: float) -> None:
    """Open one dask comm and read the peer's handshake, bounded by ``timeout``.

    Why not just ``Client(address, timeout=...)``: distributed's ``connect`` bounds the TCP connect but not the
    handshake read that follows, so a listener that accepts and stays silent hangs it forever; and a peer speaking
    another protocol has its first 8 bytes read as a frame length (an HTTP reply asks for exabytes: MemoryError).
    Here both are bounded, and any failure to read a handshake means "not a dask scheduler"."""
    import asyncio

    async def handshake() -> Any:
        from distributed.comm import connect
        from distributed.security import Security
        comm = await connect(address, timeout=timeout, **Security().get_connection_args("client"))
        try:
            return comm.remote_info
        finally:
            comm.abort()

    def probe() -> Any:
        return asyncio.run(asyncio.wait_for(handshake(), timeout))

    try:
        info = _in_thread(probe, timeout + 2.0, "dask handshake")
    except (TimeoutError, asyncio.TimeoutError):
        raise SchedulerError(f"{address} accepted the connection but sent no dask handshake within {timeout:g} s: "
                             "it is not a dask scheduler (or one too busy to answer)", hint=_HINT,
                             cli_hint=_CLI_HINT) from None
    except (MemoryError, OverflowError):  # its first 8 bytes, read as a frame length, asked for exabytes
        raise SchedulerError(f"{address} answered, but not in the dask protocol (its reply starts with an impossible "
                             "message length): it is not a dask scheduler", hint=_HINT, cli_hint=_CLI_HINT) from None
    except Exception as exc:  # msgpack errors, CommClosedError...: the peer is not speaking dask
        raise SchedulerError(f"{address} answered, but not as a dask scheduler ({type(exc).__name__}: "
                             f"{_short(exc)})", hint=_HINT, cli_hint=_CLI_HINT) from None
    if not isinstance(info, dict) or "compression" not in info:
        raise SchedulerError(f"{address} answered, but not with a dask handshake", hint=_HINT, cli_hint=_CLI_HINT)


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 120 else text[:117] + "..."


def connect_scheduler(address: str, timeout_s: float | None = None) -> Any:
    """A ``distributed.Client`` on the scheduler at ``address`` (not "local"), after :func:`check_scheduler`; the
    client's own start is bounded too. Raises SchedulerError (one line) on any failure."""
    full = check_scheduler(address, timeout_s)
    if full == "local":
        raise UsageError("connect_scheduler takes a scheduler address; use scheduler_session('local', workers) "
                         "for a LocalCluster", argument="address")
    timeout = scheduler_timeout(timeout_s)
    from distributed import Client
    try:
        return _in_thread(lambda: Client(full, timeout=timeout, set_as_default=False), 3 * timeout + 2.0,
                          "dask client")
    except TimeoutError:
        raise SchedulerError(f"the dask client on {full} did not start within {3 * timeout + 2.0:g} s", hint=_HINT,
                             cli_hint=_CLI_HINT) from None
    except Exception as exc:
        raise SchedulerError(f"could not start a dask client on {full} ({type(exc).__name__}: {_short(exc)})",
                             hint=_HINT, cli_hint=_CLI_HINT) from None


@contextmanager
def scheduler_session(scheduler: str, workers: int = 1, timeout_s: float | None = None) -> Iterator[Any]:
    """A ``distributed.Client`` for ``scheduler`` for the ``with`` block: "local" starts (and then stops) a
    LocalCluster of ``workers`` processes; an address goes through :func:`connect_scheduler`."""
    if scheduler == "local":
        _import_distributed()
        from distributed import Client, LocalCluster
        cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster, set_as_default=False)
    else:
        cluster, client = None, connect_scheduler(scheduler, timeout_s)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
