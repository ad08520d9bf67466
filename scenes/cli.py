"""``lattice demo`` and ``lattice serve`` (pyproject.toml's ``lattice.commands`` entry points).

``lattice demo [--scene ct|jaw|lesson|all]`` starts the session server (the options of
``lattice serve``) and builds each chosen scene in a session of its own, then prints a
presenter and a viewer link per scene; ``make demo`` runs it with ``all``.
``lattice serve --demo`` is the same thing spelt as a server option. ``lattice demo --offline``
renders the built-in generated model to ``out/demo`` without a server (a check that rounding
and offscreen rendering work on this machine).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import scenes
from session.cli import add_server_options, run_serve

ALL = "all"


def _scene_option(parser: argparse.ArgumentParser, default: str | None) -> None:
    parser.add_argument(
        "--scene",
        action="append",
        choices=[*scenes.SCENES, ALL],
        help=f"a demo scene to build (repeatable; {ALL}: every scene that exists"
        + (", the default)" if default else ")"),
    )


def add_demo(parser: argparse.ArgumentParser) -> None:
    """serve the demo scenes, one session each"""
    add_server_options(parser)
    _scene_option(parser, ALL)
    parser.add_argument(
        "--offline",
        action="store_true",
        help="no server: round and render the built-in generated model into --out-dir",
    )
    parser.add_argument(
        "--out-dir", default="out/demo", type=Path, help="where --offline writes (out/demo)"
    )
    parser.set_defaults(func=_run_demo, demo=True)


def add_serve(parser: argparse.ArgumentParser) -> None:
    """run the session server (--demo: with the demo scenes)"""
    add_server_options(parser)
    parser.add_argument(
        "--demo", action="store_true", help="build the demo scenes (as lattice demo); see --scene"
    )
    _scene_option(parser, None)
    parser.set_defaults(func=_run_serve)


def _refuse(message: str) -> SystemExit:
    """The exit of a command-line input error: ``lattice: error: <message>``, status 2."""
    print(f"lattice: error: {message}", file=sys.stderr)
    return SystemExit(2)


def chosen(args: argparse.Namespace) -> list[str]:
    """The scenes to build: ``--scene`` names in order (``all``: every scene that exists); a
    listed scene whose module is missing is refused (status 2)."""
    names = args.scene or [ALL]
    out: list[str] = []
    for name in names:
        for one in scenes.available() if name == ALL else [name]:
            if one not in out:
                out.append(one)
    for name in out:
        try:
            scenes.load(name)
        except scenes.SceneMissing as exc:
            raise _refuse(str(exc)) from None
    return out


def _run_demo(args: argparse.Namespace) -> int:
    if args.offline:
        from lattice_core.demo import run

        run(out_dir=args.out_dir)
        return 0
    return _serve_scenes(args, chosen(args))


def _run_serve(args: argparse.Namespace) -> int:
    if not args.demo:
        if args.scene:
            raise _refuse("--scene needs --demo")
        return run_serve(args)
    return _serve_scenes(args, chosen(args))


def _serve_scenes(args: argparse.Namespace, names: list[str]) -> int:
    async def build(running) -> None:
        from scenes.stage import build_scene

        server = running.server
        for name in names:
            session = await build_scene(server, name)
            module = scenes.load(name)
            signer = server.signer
            host = server.link(signer.mint(session, "host", name="Host"))
            presenter = server.link(signer.mint(session, "presenter", name="Presenter"))
            # One link for the whole audience: each page that opens it is a participant of its
            # own, asked for a name.
            viewers = server.link(signer.mint(session, "viewer", reusable=True))
            print(
                f"\n{name}: {module.TITLE}\n  host:      {host}\n  presenter: {presenter}"
                f"\n  viewers:   {viewers}"
            )
        print(flush=True)
        sys.stderr.flush()

    return run_serve(args, after_start=build)
