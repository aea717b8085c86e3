"""The ``rsp-zoo`` command line (``main``). Internals: ``_main`` (the parser and the light
commands: list, info, download, import, verify, publish), ``_encoder`` (embed, export) and
``_common`` (argument types shared with the ``eval`` subcommands)."""

from __future__ import annotations

from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``rsp-zoo`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit code."""
    from rsp_zoo.cli._main import main as run

    return run(argv)


__all__ = ["main"]
