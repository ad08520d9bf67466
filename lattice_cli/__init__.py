"""The ``lattice`` command: the product's composition root, above every package it dispatches to.

Each package registers its own subcommands as entry points of the group ``lattice.commands``
in pyproject.toml, one line per command: ``name = "module:add_function"``. The function
receives its argparse sub-parser, adds its arguments and sets ``func`` through
``parser.set_defaults(func=handler)``; ``handler(args)`` returns the exit code. The first line
of the function's docstring is the command's one-line help (and its description unless the
function sets another). Nothing here names a package's commands, and no package names another's.

Only the chosen command's module is imported, so ``lattice info`` never loads the session
server. ``lattice --help`` (or no command, or an unknown one) imports every command's module to
list them with their help, grouped by floor (:data:`FLOORS`), then by module and by where the
function is defined in it.

Errors in input (LatticeMeshError, including file errors, and OSError) print
``lattice: error: <message>`` to stderr and exit with status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import EntryPoint, PackageNotFoundError, entry_points, version

GROUP = "lattice.commands"
#: The packages from the lowest floor up: the order in which ``lattice --help`` lists commands.
FLOORS = ("lattice_core", "session", "clients", "replay")

AddCommand = Callable[[argparse.ArgumentParser], None]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``lattice`` command line; returns the process exit status."""
    from lattice_core.errors import LatticeMeshError

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (LatticeMeshError, OSError) as exc:
        print(f"{parser.prog}: error: {_describe(exc)}", file=sys.stderr)
        return 2


def commands() -> dict[str, EntryPoint]:
    """The registered commands by name (reading the installed metadata, importing nothing)."""
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def build_parser(command: str | None) -> argparse.ArgumentParser:
    """The ``lattice`` parser; only ``command``'s module is imported when it is registered,
    else every command's (to list them in the help)."""
    parser = argparse.ArgumentParser(
        prog="lattice", description="Lattice meshes: inspect, round, tessellate, share."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    registered = commands()
    if command in registered:
        # The others still get a (help-less) parser each, so argparse knows every name.
        for name in sorted(registered):
            if name == command:
                add = registered[name].load()
                _add(sub, name, add)
            else:
                sub.add_parser(name)
        return parser
    loaded = {name: ep.load() for name, ep in registered.items()}
    for name in sorted(loaded, key=lambda name: _listing_key(registered[name], loaded[name])):
        _add(sub, name, loaded[name])
    return parser


def _add(sub: argparse._SubParsersAction, name: str, add: AddCommand) -> None:
    help_text = (add.__doc__ or "").strip().partition("\n")[0] or None
    add(sub.add_parser(name, help=help_text, description=help_text))


def _listing_key(ep: EntryPoint, add: AddCommand) -> tuple[int, str, int]:
    top = ep.module.split(".")[0]
    floor = FLOORS.index(top) if top in FLOORS else len(FLOORS)
    return floor, ep.module, add.__code__.co_firstlineno


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return str(exc)


def _version() -> str:
    try:
        return version("lattice-session")
    except PackageNotFoundError:
        return "unknown"
