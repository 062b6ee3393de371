"""MkDocs hook: the CLI reference, generated from pcstream's argparse parser at build time.

``on_page_markdown`` replaces the marker ``<!-- cli-reference -->`` on a page with the
``--help`` of ``pcstream`` and of every subcommand ``pcstream.cli.build_parser()`` knows,
so a new subcommand appears in the docs without editing them.
"""
from __future__ import annotations

import argparse
import os
from typing import Any

MARKER = "<!-- cli-reference -->"
WIDTH = "100"  # argparse wraps help to $COLUMNS: fixed, so the page does not depend on the terminal


def _subcommands(top: argparse.ArgumentParser, named: dict[str, argparse.ArgumentParser]
                 ) -> dict[str, argparse.ArgumentParser]:
    """Every subcommand: those ``build_parser`` names, then any other the top parser holds."""
    found = dict(named)
    for action in top._actions:  # noqa: SLF001 - argparse keeps its subparsers nowhere public
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            for name, parser in action.choices.items():
                found.setdefault(name, parser)
    return found


def _summaries(top: argparse.ArgumentParser) -> dict[str, str]:
    out: dict[str, str] = {}
    for action in top._actions:  # noqa: SLF001
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            for choice in action._choices_actions:  # noqa: SLF001
                out[choice.dest] = choice.help or ""
    return out


def _help(parser: argparse.ArgumentParser) -> str:
    previous = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        return parser.format_help().rstrip()
    finally:
        if previous is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = previous


def cli_reference() -> str:
    """The reference as Markdown: a table of the subcommands, then each one's full help."""
    from pcstream.cli import build_parser

    top, named = build_parser()
    commands = _subcommands(top, named)
    summaries = _summaries(top)
    lines = ["| command | what it does |", "|---|---|"]
    lines += [f"| [`pcstream {name}`](#pcstream-{name}) | {summaries.get(name, '')} |" for name in commands]
    lines += ["", "## pcstream", "", "```text", _help(top), "```"]
    for name, parser in commands.items():
        lines += ["", f"## pcstream {name}", "", "```text", _help(parser), "```"]
    return "\n".join(lines) + "\n"


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    if MARKER not in markdown:
        return markdown
    return markdown.replace(MARKER, cli_reference())
