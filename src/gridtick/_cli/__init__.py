"""The ``gridtick`` command line: ``gridtick bench`` and ``gridtick audit``.

Kept import-light: the bench worker subprocess imports this package too, and
each subcommand's module is imported only when that subcommand is chosen.
User mistakes exit 2 with one line naming the flag and the rule, never a
traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import NoReturn

from ._units import UsageError

__all__ = ["main"]

_SUBCOMMANDS = {
    "bench": "A/B benchmark: GRID vs LEGACY vs a bare timerfd, on asyncio and uvloop.",
    "audit": "Audit a structlog JSON-lines log: lateness, drift, slot accounting.",
}


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``prog: error: ...``) and exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        words = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(self._values_kept(words), namespace)

    def _values_kept(self, words: list[str]) -> list[str]:
        """``--flag -1ms`` as ``--flag=-1ms``: argparse would take a value that starts with
        ``-`` (other than a plain negative number) for a flag, and fail with "expected one
        argument" instead of letting the flag's own check name the rule it breaks."""
        out: list[str] = []
        i = 0
        while i < len(words):
            word = words[i]
            if word == "--":
                out.extend(words[i:])
                break
            nxt = words[i + 1] if i + 1 < len(words) else None
            action = self._value_flag(word)
            if (
                action is not None
                and nxt is not None
                and nxt.startswith("-")
                and nxt != "--"
                and len(nxt) > 1
                and self._flag_named(nxt) is None
            ):
                out.append(f"{word}={nxt}")
                i += 2
                continue
            out.append(word)
            i += 1
        return out

    def _flag_named(self, word: str) -> argparse.Action | None:
        """The action ``word`` names (exactly, or a unique ``--`` abbreviation)."""
        flag = word.split("=", 1)[0]
        actions = self._option_string_actions
        if flag in actions:
            return actions[flag]
        if flag.startswith("--") and self.allow_abbrev:
            hits = {id(a): a for s, a in actions.items() if s.startswith(flag)}
            if len(hits) == 1:
                return next(iter(hits.values()))
        return None

    def _value_flag(self, word: str) -> argparse.Action | None:
        """The action of ``word`` if it is a flag that takes exactly one value."""
        if "=" in word or not word.startswith("-"):
            return None
        action = self._flag_named(word)
        if action is None or action.nargs is not None or not action.option_strings:
            return None
        return action


def _load(command: str) -> ModuleType | None:
    """The module implementing ``command``, or None if this build does not ship it."""
    name = f"{__name__}.{command}"
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name != name:
            raise  # a real missing dependency inside the module: let it surface
        return None


def _chosen(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv`` (first non-option word), if any."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def _build_parser(argv: Sequence[str]) -> tuple[argparse.ArgumentParser, dict[str, _Parser]]:
    """The ``gridtick`` parser and its subcommands' parsers, by name."""
    from .. import __version__

    parser = _Parser(prog="gridtick", description="Cyclic tasks on an absolute grid.")
    parser.add_argument("--version", action="version", version=f"gridtick {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    chosen = _chosen(argv)
    subparsers: dict[str, _Parser] = {}
    for command, summary in _SUBCOMMANDS.items():
        p = sub.add_parser(command, help=summary, description=summary)
        subparsers[command] = p
        if command != chosen:
            continue  # only the chosen subcommand's module is imported
        module = _load(command)
        if module is None:
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
            p.set_defaults(run=_missing(command))
        else:
            module.add_arguments(p)
            p.set_defaults(run=module.run)
    return parser, subparsers


def _missing(command: str) -> Callable[[argparse.Namespace], int]:
    def run(_args: argparse.Namespace) -> int:
        print(
            f"gridtick {command}: error: this gridtick build has no `{command}` command "
            f"(module gridtick._cli.{command} is missing)",
            file=sys.stderr,
        )
        return 2

    return run


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``gridtick`` command line; return the exit status."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser, subparsers = _build_parser(args_list)
    try:
        args, extra = parser.parse_known_args(args_list)
        if extra:  # named by the subcommand they were given to, with its --help
            subparsers.get(args.command, parser).error(
                f"unrecognized arguments: {' '.join(extra)}"
            )
    except SystemExit as exc:  # --help, --version and usage errors exit from argparse
        return exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 2
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        return run(args)
    except UsageError as exc:
        print(f"gridtick {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gridtick {args.command}: interrupted", file=sys.stderr)
        return 130
