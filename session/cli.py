"""``lattice serve`` and ``lattice token`` (registered in lattice_core/cli.py's COMMANDS)."""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import signal
import sys
from pathlib import Path

from session.auth import ADMIN_SESSION, DEFAULT_TTL, signer_for
from session.ops import ROLES

DEFAULT_DATA = "lattice-data"


def add_serve(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8765, help="TCP port; 0 picks a free one")
    parser.add_argument("--data", default=DEFAULT_DATA, help=f"data dir (default ./{DEFAULT_DATA})")
    parser.add_argument(
        "--demo",
        action="store_true",
        help="create a demo session with the built-in model; print its links",
    )
    parser.add_argument(
        "--demo-anatomy",
        choices=("phantom", "generated"),
        default="phantom",
        help="demo models: reconstructed from the head phantom (default; slow on the first "
        "start only) or one generated mandible (instant)",
    )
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
        help="bytes of one dense-mesh or recording upload (default 256 MiB)",
    )
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    parser.set_defaults(func=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    return asyncio.run(_serve(args))


async def _serve(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from session.listener import ConnectionLimits
    from session.protocol import Limits
    from session.server import ServerConfig, start_server

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    limits = Limits()
    if args.rate_limit is not None:
        if args.rate_limit <= 0:
            raise SystemExit(f"--rate-limit={args.rate_limit} must be positive")
        limits = replace(limits, rate=args.rate_limit, burst=max(1, int(2 * args.rate_limit)))
    for name in ("max_connections", "max_connections_per_ip", "max_upload"):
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
        heartbeat=args.heartbeat,
        connections=ConnectionLimits(
            max_connections=args.max_connections,
            max_per_address=args.max_connections_per_ip,
            head_timeout=args.head_timeout,
        ),
    )
    if args.socket_send_buffer is not None:
        if args.socket_send_buffer < 0:
            raise SystemExit(f"--socket-send-buffer={args.socket_send_buffer} must be >= 0")
        config.socket_send_buffer = args.socket_send_buffer or None
    running = await start_server(config, args.host, args.port)
    print(
        f"lattice serve: listening on {running.url} (data: {Path(args.data).resolve()})", flush=True
    )
    if args.demo:
        from session.demo import setup_demo

        session = await setup_demo(running.server, anatomy=args.demo_anatomy)
        signer = running.server.signer
        link = running.server.link
        print(f"host:      {link(signer.mint(session, 'host', name='Host'))}")
        print(f"presenter: {link(signer.mint(session, 'presenter', name='Presenter'))}")
        # One link for the whole audience: each page that opens it is a participant who is
        # asked for a name.
        print(f"viewers:   {link(signer.mint(session, 'viewer', reusable=True))}", flush=True)
    # Everything allocated so far (modules, the demo's models) lives as long as the server: keep
    # it out of the collector's scans, which otherwise stall the event loop (bench/load.py saw
    # 89 ms pauses with 1,000 clients).
    gc.freeze()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    print("lattice serve: shutting down", file=sys.stderr, flush=True)
    await running.stop()
    return 0


def add_token(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="the server's data dir (holds secret.key)")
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
    created = asyncio.run(ensure_session(args.data, args.session))
    if created:
        print(f"lattice token: created session {args.session!r}", file=sys.stderr)
    print(token if args.token_only else f"{args.url.rstrip('/')}/join#token={token}")
    return 0


async def ensure_session(data_dir: str | Path, session: str) -> bool:
    """Create the session in the data dir's store if missing; True if it was created."""
    from session.clock import MonotonicClock
    from session.store import SessionExists, open_store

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
