"""``shieldkit verify ... --backend ray [--address ADDR]``: the streaming check's chunks, or the
compositional check's chunks of triples, as Ray tasks.

Each chunk of the state index range is one task (``check_chunk_bytes``, one CPU); the shield
travels once through Ray's object store, each task returns its chunk's ``.npz`` bytes, and the
driver reduces the chunks in index order exactly as the local run does, so the result is
identical (liveness runs on the driver, from the chunks' allowed masks). The compositional
check of a local-view shield shards the same way (``compositional_ray_runner``): each chunk of
(class, offset, class) triples is one task, the plan travels once, the driver realizes the
violations from the chunks in index order. Ray is imported
lazily, started locally when no address is given (as ``shieldkit experiment`` does), and an
address that cannot be reached is refused with one line (exit 2) before Ray tries for minutes.

Point it at a cluster: start one (``ray start --head`` on one machine, ``ray start
--address HEAD:6379`` on the others, each with shieldkit installed), then ``shieldkit verify
SHIELD --backend ray --address HEAD:6379``, or ``--address auto`` on a cluster node.
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from shieldkit.errors import ShieldkitError
from shieldkit.shield_meta import Shield
from shieldkit.verify.streaming import ChunkPlan, ChunkResult, check_chunk_bytes

CONNECT_TIMEOUT_S = 5.0
"""Seconds to wait for a TCP connection to the cluster's address before giving up."""


def _host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of ``host:port`` or ``ray://host:port`` (None for ``auto``/``local``)."""
    addr = address.strip()
    if addr in ("auto", "local", ""):
        return None
    if "://" in addr:
        addr = addr.split("://", 1)[1]
    host, sep, port = addr.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ShieldkitError(f"--address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto")
    return host.strip("[]"), int(port)


def check_reachable(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """ShieldkitError (one line) unless a TCP connection to ``address`` opens in ``timeout``."""
    target = _host_port(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=timeout):
            return
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ShieldkitError(
            f"cannot reach the Ray cluster at {address} ({reason}); start it with "
            "'ray start --head' or check the address"
        ) from None


@contextmanager
def ray_session(address: str | None, num_cpus: int | None = None) -> Iterator[Any]:
    """The ``ray`` module, connected: to the cluster at ``address``, else a local Ray with
    ``num_cpus`` CPUs (all by default); one that this call started is shut down on exit, one
    already running is left running. ShieldkitError (one line) without Ray or a cluster."""
    try:
        import ray
    except ImportError:
        raise ShieldkitError("the ray backend needs Ray: pip install 'shieldkit[ray]'") from None
    if address is not None:
        check_reachable(address)
    started = not ray.is_initialized()
    if started:
        try:
            ray.init(
                address=address,
                num_cpus=num_cpus if address is None else None,
                include_dashboard=False,
                logging_level=logging.ERROR,
                log_to_driver=False,
            )
        except (ConnectionError, RuntimeError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ShieldkitError(f"cannot connect to Ray at {address}: {first}") from None
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def ray_runner(address: str | None, num_cpus: int | None = None) -> Any:
    """A ``verify.streaming.Runner`` that runs the chunks as Ray tasks.

    ``address``: the cluster (None: a local Ray with ``num_cpus`` CPUs, all by default).
    """

    def run(
        shield: Shield, plan: ChunkPlan, ranges: list[tuple[int, int]]
    ) -> Iterator[ChunkResult]:
        with ray_session(address, num_cpus) as ray:
            task = ray.remote(num_cpus=1)(check_chunk_bytes)
            shield_ref = ray.put(shield)
            pending = {task.remote(shield_ref, plan, lo, hi): (lo, hi) for lo, hi in ranges}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    lo, hi = pending.pop(ref)
                    # Checked as a chunk read from a work directory is (a BadChunk is exit 2).
                    yield ChunkResult.from_bytes(ray.get(ref), plan, lo, hi)

    return run


def compositional_ray_runner(address: str | None, num_cpus: int | None = None) -> Any:
    """A ``verify.compositional.Runner`` that checks the chunks of (class, offset, class)
    triples as Ray tasks (``compositional.check_chunk``, one CPU each): the plan (the map's
    classes, views and the shield's sets on them) travels once through the object store, and
    the chunks come back in index order, so the result is the local one's.

    ``address``: the cluster (None: a local Ray with ``num_cpus`` CPUs, all by default).
    """
    from shieldkit.verify.compositional import Plan, TripleHits, check_chunk

    def run(plan: Plan, ranges: Sequence[tuple[int, int]]) -> list[list[TripleHits]]:
        with ray_session(address, num_cpus) as ray:
            task = ray.remote(num_cpus=1)(check_chunk)
            plan_ref = ray.put(plan)
            refs = [task.remote(plan_ref, lo, hi) for lo, hi in ranges]
            out: list[list[TripleHits]] = ray.get(refs)
            return out

    return run
