"""Where a benchmark's figures go: printed and written as one JSON file, with the command that made them."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def command_line(script: str) -> str:
    """``python SCRIPT ARGS...`` of this process: the command a results file names as its source."""
    return " ".join(["python", script, *sys.argv[1:]])


def save_figures(path: Path, figures: dict[str, Any], *, echo: bool = True) -> dict[str, Any]:
    """Print ``figures`` (unless ``echo`` is False) and write them to ``path`` (its folder made), as indented JSON."""
    text = json.dumps(figures, indent=1)
    if echo:
        print(text)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")
    print(f"wrote {path}")
    return figures
