"""The Arguments table in ``Gen3ReachAvoidEnv``'s docstring lists every task argument (``spec.TaskConfig``) with its
default."""

from __future__ import annotations

import ast
import inspect

from ms_visavoid.spec import TaskConfig
from ms_visavoid.task import Gen3ReachAvoidEnv

SECTIONS = ["## Description", "## Action Space", "## Observation Space", "## Rewards",
            "## Starting State and Randomizations", "## Reality Gap", "## Episode End", "## Arguments", "## Version History"]


def documented_arguments(doc: str) -> dict[str, object]:
    """``argument -> default`` from the rows of the table under ``## Arguments``."""
    lines = [line.strip() for line in inspect.cleandoc(doc).splitlines()]
    rows: dict[str, object] = {}
    in_table = False
    for line in lines[lines.index("## Arguments") + 1:]:
        if not line.startswith("|"):
            if in_table:
                break
            continue
        in_table = True
        name, default = (cell.strip().strip("`") for cell in line.strip("|").split("|")[:2])
        if name == "argument" or set(name) <= set("-: "):  # header and separator rows
            continue
        assert name not in rows, f"{name} is listed twice"
        rows[name] = ast.literal_eval(default)
    return rows


def signature_defaults(signature: inspect.Signature) -> dict[str, object]:
    """The task's own arguments (not ``self``, ``*args``, ``**kwargs``) and their defaults."""
    return {
        name: p.default for name, p in signature.parameters.items()
        if name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    }


def mismatches(doc: str, signature: inspect.Signature) -> list[str]:
    documented, actual = documented_arguments(doc), signature_defaults(signature)
    problems = [f"{name}: in the signature, not in the docstring" for name in actual.keys() - documented.keys()]
    problems += [f"{name}: in the docstring, not in the signature" for name in documented.keys() - actual.keys()]
    problems += [
        f"{name}: docstring default {documented[name]!r}, signature default {actual[name]!r}"
        for name in documented.keys() & actual.keys()
        if actual[name] is inspect.Parameter.empty or documented[name] != actual[name]
    ]
    return sorted(problems)


def test_arguments_table_matches_the_signature():
    assert mismatches(Gen3ReachAvoidEnv.__doc__, inspect.signature(TaskConfig)) == []


def test_the_check_catches_a_changed_default_and_a_missing_row():
    doc = Gen3ReachAvoidEnv.__doc__
    signature = inspect.signature(TaskConfig)
    changed = signature.replace(parameters=[
        p.replace(default=11.0) if name == "c_target" else p for name, p in signature.parameters.items()
    ])
    assert mismatches(doc, changed) == ["c_target: docstring default 10.0, signature default 11.0"]
    without_row = "\n".join(line for line in doc.splitlines() if "``camera_size``" not in line)
    assert mismatches(without_row, signature) == ["camera_size: in the signature, not in the docstring"]


def test_docstring_has_the_specification_sections():
    lines = [line.strip() for line in inspect.cleandoc(Gen3ReachAvoidEnv.__doc__).splitlines()]
    assert [line for line in lines if line.startswith("## ")] == SECTIONS
