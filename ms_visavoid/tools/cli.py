"""How every script of the project ends on bad input: one line, no traceback."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def run_command_line(main: Callable[[], Any], script: str) -> None:
    """Run a script's ``main`` from the command line (``python eval/evaluate.py``, ``python -m ms_visavoid.tools.demos``
    or its console script): bad input (a ``ValueError`` or ``FileNotFoundError``) ends it with one line,
    "``script``: error: ...", without a traceback."""
    try:
        main()
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"{script}: error: {e}") from None
