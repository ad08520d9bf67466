"""The session server's command line: its options, :func:`run_serve`, and ``lattice token``.

``lattice serve`` itself is registered by the scenes package (scenes/cli.py), which adds
``--demo`` on top of :func:`add_server_options` and builds the demo scenes once the server
listens; ``lattice token`` is registered here (pyproject.toml's ``lattice.commands`` entry
points), and ``python -m session serve`` runs the server alone (:func:`add_serve`).
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import signal
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TYPE_CHECKING

from session.auth import ADMIN_SESSION, DEFAULT_TTL, TokenSigner, signer_for
from session.ops import ROLES

if TYPE_CHECKING:
    from session.server import RunningServer

DEFAULT_DATA = "lattice-data"


def add_server_options(parser: argparse.ArgumentParser) -> None:
    """The options of the server (address, data dir, limits) that :func:`run_serve` reads."""
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8765, help="TCP port; 0 picks a free one")
    parser.add_argument("--data", default=DEFAULT_DATA, help=f"data dir (default ./{DEFAULT_DATA})")
    parser.add_argument("--public-url", help="base URL for join links (default http://HOST:PORT)")
    parser.add_argument("--rate-limit", type=float, help="frames/s per connection (default 120)")
    parser.add_argument(
        "--socket-send-buffer",
        type=int,
        help="SO_SNDBUF of each WebSocket socket in bytes, the kernel's share of a slow "
        "client's memory (default 65536; 0: the kernel's autotuned default)",
    )
    parser.add_argument(
        "--max-connections",
        type=int,
        help="open connections in total (default: the file-descriptor limit less 64, "
        "at most 10,000); more are closed at once",
    )
    parser.add_argument(
        "--max-connections-per-ip",
        type=int,
        default=1024,
        help="open connections from one source address (default 1024)",
    )
    parser.add_argument(
        "--head-timeout",
        type=float,
        default=5.0,
        help="seconds a new connection may take to send its request head (default 5)",
    )
    parser.add_argument(
        "--heartbeat",
        type=float,
        default=5.0,
        help="seconds of silence before the server pings a WebSocket client; one silent for "
        "twice that, which reads nothing meanwhile, is closed (default 5)",
    )
    parser.add_argument(
        "--max-upload",
        type=int,
        default=256 << 20,
        help="bytes of one dense-mesh, volume or recording upload (default 256 MiB)",
    )
    parser.add_argument(
        "--max-volume-bytes",
        type=int,
        default=1 << 30,
        help="bytes of the samples of one parsed volume; a file whose header claims more is "
        "refused before anything is allocated (default 1 GiB)",
    )
    parser.add_argument(
        "--store",
        metavar="URL",
        help="redis://HOST:PORT/DB (or rediss://, password in $LATTICE_REDIS_PASSWORD): share "
        "sessions with other processes on that Redis; default: the SQLite store in --data",
    )
    parser.add_argument("--redis-prefix", default="lattice", help="Redis key prefix")
    parser.add_argument(
        "--redis-lease-ms",
        type=int,
        default=2000,
        help="how long a session's owner keeps it without renewing (ms, default 2000): "
        "the failover time is about this",
    )
    parser.add_argument(
        "--redis-retain",
        type=int,
        default=10_000,
        help="records kept in a session's stream behind its latest snapshot (default 10000); "
        "older ones move to compressed archive chunks",
    )
    parser.add_argument(
        "--redis-wait-replicas",
        type=int,
        default=0,
        help="replicas every append waits for (WAIT) before an ack (default 0)",
    )
    parser.add_argument(
        "--allow-volatile-store",
        action="store_true",
        help="start even if Redis's configuration does not make appends durable",
    )
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")


def add_serve(parser: argparse.ArgumentParser) -> None:
    """run the session server alone (``python -m session serve``; ``lattice serve`` adds
    ``--demo``)"""
    add_server_options(parser)
    parser.set_defaults(func=run_serve)


#: Called with the started server before it serves (the demo scenes are built this way).
AfterStart = Callable[["RunningServer"], Awaitable[None]]


def run_serve(args: argparse.Namespace, after_start: AfterStart | None = None) -> int:
    """Serve until SIGINT or SIGTERM, with the options of :func:`add_server_options`; runs
    ``after_start(running)`` once the server listens."""
    return asyncio.run(_serve(args, after_start))


async def _serve(args: argparse.Namespace, after_start: AfterStart | None) -> int:
    from dataclasses import replace

    from session.listener import ConnectionLimits
    from session.protocol import Limits
    from session.server import ServerConfig, start_server
    from session.store import StoreError

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    limits = Limits()
    if args.rate_limit is not None:
        if args.rate_limit <= 0:
            raise SystemExit(f"--rate-limit={args.rate_limit} must be positive")
        limits = replace(limits, rate=args.rate_limit, burst=max(1, int(2 * args.rate_limit)))
    for name in ("max_connections", "max_connections_per_ip", "max_upload", "max_volume_bytes"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise SystemExit(f"--{name.replace('_', '-')}={value} must be at least 1")
    for name in ("head_timeout", "heartbeat"):
        if getattr(args, name) <= 0:
            raise SystemExit(f"--{name.replace('_', '-')}={getattr(args, name)} must be positive")
    config = ServerConfig(
        Path(args.data),
        limits=limits,
        public_url=args.public_url,
        max_upload=args.max_upload,
        max_volume_bytes=args.max_volume_bytes,
        heartbeat=args.heartbeat,
        connections=ConnectionLimits(
            max_connections=args.max_connections,
            max_per_address=args.max_connections_per_ip,
            head_timeout=args.head_timeout,
        ),
        store_url=args.store,
        redis_prefix=args.redis_prefix,
        redis_lease_ms=args.redis_lease_ms,
        redis_retain=args.redis_retain,
        redis_wait_replicas=args.redis_wait_replicas,
        allow_volatile_store=args.allow_volatile_store,
    )
    if args.socket_send_buffer is not None:
        if args.socket_send_buffer < 0:
            raise SystemExit(f"--socket-send-buffer={args.socket_send_buffer} must be >= 0")
        config.socket_send_buffer = args.socket_send_buffer or None
    try:
        running = await start_server(config, args.host, args.port)
    except (StoreError, ValueError) as exc:
        raise SystemExit(f"lattice serve: {exc}") from None
    where = args.store or f"data: {Path(args.data).resolve()}"
    print(f"lattice serve: listening on {running.url} ({where})", flush=True)
    print(f"lattice serve: {running.server.durability}", file=sys.stderr, flush=True)
    if after_start is not None:
        try:
            await after_start(running)
        except BaseException:
            await running.stop()
            raise
    # Everything allocated so far (modules, the demo's models) lives as long as the server: keep
    # it out of the collector's scans, which otherwise stall the event loop (bench/load.py saw
    # 89 ms pauses with 1,000 clients).
    gc.freeze()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    loop.add_signal_handler(signal.SIGUSR1, _dump_tasks)
    await stop.wait()
    print("lattice serve: shutting down", file=sys.stderr, flush=True)
    await running.stop()
    return 0


def _dump_tasks() -> None:
    """SIGUSR1: print what every task of the server waits on (for an operator whose server
    does not answer or does not stop)."""
    for task in asyncio.all_tasks():
        print(f"-- task {task.get_name()}", file=sys.stderr)
        task.print_stack(limit=8, file=sys.stderr)
    sys.stderr.flush()


def add_token(parser: argparse.ArgumentParser) -> None:
    """print a join link for a session"""
    parser.add_argument("--data", help="the server's data dir (holds secret.key)")
    parser.add_argument(
        "--store",
        metavar="URL",
        help="instead of --data: the servers' Redis (redis://HOST:PORT/DB), which holds the "
        "secret and the sessions",
    )
    parser.add_argument("--redis-prefix", default="lattice", help="Redis key prefix")
    parser.add_argument("--session", help="session id; created if it does not exist")
    parser.add_argument("--role", default="viewer", choices=ROLES, help="default viewer")
    parser.add_argument("--name", default="", help="participant name shown to others")
    parser.add_argument("--participant", help="participant id (default: a new random one)")
    parser.add_argument(
        "--reusable",
        action="store_true",
        help="a link for several people: every page that opens it is a participant of its own",
    )
    parser.add_argument(
        "--ttl",
        type=float,
        default=DEFAULT_TTL,
        help=f"seconds the token is valid (default {DEFAULT_TTL:.0f})",
    )
    parser.add_argument(
        "--url", default="http://127.0.0.1:8765", help="server base URL for the link"
    )
    parser.add_argument(
        "--admin",
        action="store_true",
        help="mint an admin token (create/list sessions over HTTP) instead",
    )
    parser.add_argument("--token-only", action="store_true", help="print the bare token")
    parser.set_defaults(func=run_token)


def run_token(args: argparse.Namespace) -> int:
    if (args.data is None) == (args.store is None):
        raise SystemExit("lattice token: give --data DIR or --store redis://... (one of them)")
    if args.store is not None:
        from session.store_redis import secret_from_redis, sync_client

        client = sync_client(args.store)
        signer = TokenSigner(secret_from_redis(client, args.redis_prefix))
        client.close()
    else:
        signer = signer_for(args.data)
    if args.admin:
        token = signer.mint(ADMIN_SESSION, "host", name=args.name or "admin", ttl=args.ttl)
        print(token)
        return 0
    if not args.session:
        raise SystemExit("lattice token: --session is required (or --admin)")
    token = signer.mint(
        args.session,
        args.role,
        name=args.name,
        ttl=args.ttl,
        participant=args.participant,
        reusable=args.reusable,
    )
    created = asyncio.run(
        ensure_session(args.data, args.session, store_url=args.store, prefix=args.redis_prefix)
    )
    if created:
        print(f"lattice token: created session {args.session!r}", file=sys.stderr)
    print(token if args.token_only else f"{args.url.rstrip('/')}/join#token={token}")
    return 0


async def ensure_session(
    data_dir: str | Path | None,
    session: str,
    *,
    store_url: str | None = None,
    prefix: str = "lattice",
) -> bool:
    """Create the session in the data dir's store (or the Redis at ``store_url``) if missing;
    True if it was created."""
    from session.clock import MonotonicClock
    from session.store import OpLog, SessionExists, open_store

    store: OpLog
    if store_url is not None:
        from session.store_redis import RedisOpLog, connect

        store = RedisOpLog(connect(store_url), node="lattice-token", prefix=prefix)
    else:
        assert data_dir is not None
        store = open_store(data_dir)
    try:
        if await store.get_session(session) is not None:
            return False
        try:
            await store.create_session(session, created=MonotonicClock().now())
        except SessionExists:
            return False
        return True
    finally:
        await store.close()
