"""A recipe's arguments: a dataclass with one docstring per field (CleanRL style), parsed into an
``argparse`` CLI whose help texts are those docstrings (read from the source)."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
from typing import TypeVar

T = TypeVar("T")


def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` for fields followed by a string literal in the class body."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def parse_args(cls: type[T], argv: list[str] | None = None) -> T:
    """Build ``cls`` from the command line: ``--field-name VALUE`` per field (``--flag`` /
    ``--no-flag`` for booleans), defaults from the dataclass."""
    docs = field_docs(cls)
    parser = argparse.ArgumentParser(description=(cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else None,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    hints = {f.name: f.type for f in dataclasses.fields(cls)}
    for f in dataclasses.fields(cls):
        kind = eval(hints[f.name], vars(inspect.getmodule(cls))) if isinstance(hints[f.name], str) else hints[f.name]
        flag = "--" + f.name.replace("_", "-")
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=docs.get(f.name))
        else:
            parser.add_argument(flag, type=kind, default=f.default, help=docs.get(f.name), dest=f.name)
    return cls(**vars(parser.parse_args(argv)))
