"""A recipe's arguments: a dataclass with one docstring per field (CleanRL style), parsed into an
``argparse`` CLI whose help texts are those docstrings (read from the source), and presets
(``--quick``) that fill in only what the user did not set (``--quick --runs 5`` runs 5), and the flag
every recipe shares: ``--log csv|tensorboard|none`` (``recipe_logger``); ``runner_options``, the recipes' rule for
their runners' arguments."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` for fields followed by a string literal in the class body."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


EXPLICIT = "_explicit_fields"
"""Attribute ``parse_args`` sets on the dataclass it returns: the fields given on the command line."""


LOG = "log"
"""The common flag ``--log`` (a recipe's ``Args`` need not declare it: ``parse_args`` adds it and sets the
attribute on the dataclass it returns)."""
LOG_KINDS = ("none", "csv", "tensorboard")


def _default(f: dataclasses.Field):
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def _parser(cls: type, suppress_defaults: bool) -> argparse.ArgumentParser:
    docs = field_docs(cls)
    parser = argparse.ArgumentParser(
        description=(cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else None,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    hints = {f.name: f.type for f in dataclasses.fields(cls)}
    for f in dataclasses.fields(cls):
        kind = eval(hints[f.name], vars(inspect.getmodule(cls))) if isinstance(hints[f.name], str) else hints[f.name]
        flag = "--" + f.name.replace("_", "-")
        default = argparse.SUPPRESS if suppress_defaults else _default(f)
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=docs.get(f.name))
        else:
            parser.add_argument(flag, type=kind, default=default, help=docs.get(f.name), dest=f.name)
    if LOG not in hints:
        parser.add_argument(
            "--log",
            choices=LOG_KINDS,
            default=argparse.SUPPRESS if suppress_defaults else "none",
            dest=LOG,
            help="log the learning runs through TorchRL's loggers under OUT/logs/ (tensorboard needs the "
            "[tensorboard] extra)",
        )
    return parser


def parse_args(cls: type[T], argv: list[str] | None = None) -> T:
    """Build ``cls`` from the command line: ``--field-name VALUE`` per field (``--flag`` /
    ``--no-flag`` for booleans), defaults from the dataclass. The fields given on the command line
    are recorded (``EXPLICIT``) so that ``apply_preset`` leaves them alone."""
    values = vars(_parser(cls, False).parse_args(argv))
    own_log = LOG in {f.name for f in dataclasses.fields(cls)}
    log = values[LOG] if own_log else values.pop(LOG)
    args = cls(**values)
    given = vars(_parser(cls, True).parse_args(argv))  # the same argv again: only what was typed
    object.__setattr__(args, EXPLICIT, frozenset(given))
    if not own_log:
        object.__setattr__(args, LOG, log)
    return args


def make_logger(kind: str, log_dir: str | Path, exp_name: str):
    """A TorchRL logger writing under ``log_dir/exp_name``: ``"csv"`` (``CSVLogger``), ``"tensorboard"``
    (``TensorboardLogger``, needs the ``tensorboard`` package) or ``"none"`` (None)."""
    if kind not in LOG_KINDS:
        raise ValueError(f"log: expected one of {LOG_KINDS}, got {kind!r}")
    if kind == "none":
        return None
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    if kind == "csv":
        return CSVLogger(exp_name, log_dir=str(log_dir))
    return TensorboardLogger(exp_name, log_dir=str(log_dir))


def select_preset(args: T, presets: Mapping[str, Mapping], field: str = "preset") -> T:
    """``args`` with the values of the preset ``args.<field>`` names (``--preset thesis|library``), except for the
    fields the user set (``apply_preset``'s rule); an unknown name raises ``ValueError``."""
    name = getattr(args, field)
    if name not in presets:
        raise ValueError(f"{field}: must be one of {tuple(presets)}, got {name!r}")
    return apply_preset(args, presets[name], flag=field)


def recipe_logger(args, exp_name: str):
    """The logger a recipe passes to ``BatchedRunner.run(logger=...)`` for one learning run: the kind
    from ``args.log`` (the ``--log`` flag; ``"none"`` when unset), written under ``args.out/logs/exp_name``."""
    return make_logger(getattr(args, LOG, "none"), Path(args.out) / "logs", exp_name)


def checkpoint_path(args, name: str) -> Path:
    """Where a recipe's learner ``name`` checkpoints: ``args.out/checkpoints/NAME.pt``."""
    return Path(args.out) / "checkpoints" / f"{name}.pt"


def run_learner(runner, args, name: str, label: str | None = None, progress: bool | None = None):
    """``runner.run`` as a recipe runs its learner ``name``: checkpoint ``args.out/checkpoints/NAME.pt`` every
    ``args.checkpoint_every`` steps, ``--resume``, a tqdm bar labelled ``label`` (default ``name``) when
    ``progress`` (default ``args.progress``), and ``recipe_logger(args, name)``. Returns the runner's result.
    A recipe's independent learners side by side: ``parallel.run_learners``."""
    progress = args.progress if progress is None else progress
    return runner.run(
        checkpoint=checkpoint_path(args, name),
        checkpoint_every=args.checkpoint_every,
        resume=args.resume,
        progress=(label or name) if progress else False,
        logger=recipe_logger(args, name),
    )


def runner_options(defaults: Mapping, options: Mapping, fuse) -> dict:
    """The arguments a recipe's ``make_runner(args, name, env, **options)`` passes to its ``BatchedRunner``: the
    recipe's ``defaults`` (from its args) with the caller's ``options`` over them, and ``fuse`` (the recipe's steps
    per compiled call) unless the caller gives one (absent or ``None``: the recipe's)."""
    out = {**defaults, **options}
    if out.get("fuse") is None:
        out["fuse"] = fuse
    return out


def apply_preset(args: T, preset: Mapping, flag: str = "quick") -> T:
    """``args`` with ``preset``'s values when ``args.<flag>`` is set, except for the fields the user set:
    those given on the command line (recorded by ``parse_args``) and those that differ from the
    dataclass's default (an ``Args(quick=True, runs=5)`` built in code). So ``--quick --runs 5`` runs 5.

    A recipe's ``main`` starts with ``args = apply_preset(args, QUICK)``.
    """
    if not dataclasses.is_dataclass(args) or isinstance(args, type):
        raise TypeError(f"args: expected a dataclass instance, got {type(args).__name__}")
    fields = {f.name: f for f in dataclasses.fields(args)}
    if flag not in fields:
        raise ValueError(f"flag: {type(args).__name__} has no field {flag!r}")
    unknown = sorted(set(preset) - set(fields))
    if unknown:
        raise ValueError(f"preset: {type(args).__name__} has no fields {unknown}")
    if not getattr(args, flag):
        return args
    explicit = set(getattr(args, EXPLICIT, ())) | {k for k, f in fields.items() if getattr(args, k) != _default(f)}
    out = dataclasses.replace(args, **{k: v for k, v in preset.items() if k not in explicit})
    object.__setattr__(out, EXPLICIT, frozenset(explicit))
    if LOG not in fields and hasattr(args, LOG):
        object.__setattr__(out, LOG, getattr(args, LOG))
    return out
