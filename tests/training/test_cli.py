"""Recipe CLI: presets (``--quick``) fill in only what the user did not set."""

import dataclasses
import importlib
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from auv_torchrl.training.cli import apply_preset, parse_args, runner_options


@dataclass
class Args:
    """A recipe's arguments."""

    runs: int = 100
    """independent runs"""
    episodes: int = 2000
    """episodes per run"""
    alpha: float = 0.01
    """learning rate"""
    compile: bool = True
    """torch.compile"""
    quick: bool = False
    """tiny preset"""
    tags: list = dataclasses.field(default_factory=list)
    """a default_factory field: its default is the factory's value"""


QUICK = dict(runs=4, episodes=60, compile=False)
RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def _quick(*argv):
    return apply_preset(parse_args(Args, list(argv)), QUICK)


def test_explicit_flags_override_the_preset():
    assert dataclasses.astuple(_quick("--quick")) == (4, 60, 0.01, False, True, [])
    got = _quick("--quick", "--runs", "5")
    assert (got.runs, got.episodes, got.compile) == (5, 60, False)
    assert _quick("--runs", "7", "--quick").runs == 7  # order does not matter
    assert _quick("--quick", "--runs", "100").runs == 100  # explicit, though equal to the default
    assert _quick("--quick", "--compile").compile is True  # booleans too
    assert _quick("--quick", "--episodes", "60", "--alpha", "0.5").alpha == 0.5


def test_no_preset_without_the_flag_and_args_built_in_code():
    assert _quick("--runs", "5") == Args(runs=5)
    assert apply_preset(Args(quick=True, runs=5), QUICK) == Args(quick=True, runs=5, episodes=60, compile=False)
    assert apply_preset(Args(), QUICK) == Args()


def test_recipe_quick_preset_keeps_explicit_runs():
    """The issue's case on a real recipe: ``cartpole.py --quick --runs 5`` runs 5, the rest is QUICK's."""
    if str(RECIPES) not in sys.path:
        sys.path.insert(0, str(RECIPES))
    cp = importlib.import_module("cartpole")
    args = apply_preset(cp.parse_args(cp.Args, ["--quick", "--runs", "5"]), cp.QUICK)
    assert args.runs == 5 and all(getattr(args, k) == v for k, v in cp.QUICK.items() if k != "runs")


def test_bad_presets_raise():
    with pytest.raises(ValueError, match=r"preset: Args has no fields \['rnus'\]"):
        apply_preset(Args(quick=True), {"rnus": 4})
    with pytest.raises(ValueError, match="flag: Args has no field 'fast'"):
        apply_preset(Args(), QUICK, flag="fast")
    with pytest.raises(TypeError, match="args: expected a dataclass instance"):
        apply_preset(Args, QUICK)


def test_every_recipe_gets_the_log_flag_and_its_logger_writes_under_out_logs(tmp_path):
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    from auv_torchrl.training.cli import make_logger, recipe_logger

    @dataclass
    class Rec:
        out: str = str(tmp_path)
        """output folder"""
        quick: bool = False
        """tiny preset"""
        runs: int = 100
        """runs"""

    assert recipe_logger(Rec(), "x") is None  # built in code: no logging
    assert recipe_logger(parse_args(Rec, []), "x") is None  # default --log none
    args = apply_preset(parse_args(Rec, ["--log", "csv", "--quick"]), {"runs": 2})
    assert args.runs == 2  # the preset applied, the log flag kept
    logger = recipe_logger(args, "gpomdp")
    assert isinstance(logger, CSVLogger)
    logger.log_scalar("a", 1.5, step=3)
    assert (tmp_path / "logs" / "gpomdp" / "scalars" / "a.csv").read_text() == "3,1.5\n"
    tb = recipe_logger(parse_args(Rec, ["--log", "tensorboard"]), "nac")
    assert isinstance(tb, TensorboardLogger) and Path(tb.log_dir) == tmp_path / "logs" / "nac"
    with pytest.raises(SystemExit):
        parse_args(Rec, ["--log", "wandb"])
    with pytest.raises(ValueError, match="log"):
        make_logger("wandb", tmp_path, "x")


def test_runner_options_the_callers_options_over_the_recipes_and_the_recipes_fuse_unless_given():
    defaults = {"runs": 100, "compile": True}
    assert runner_options(defaults, {}, 50) == {"runs": 100, "compile": True, "fuse": 50}
    assert runner_options(defaults, {"fuse": None, "runs": 2}, 50) == {"runs": 2, "compile": True, "fuse": 50}
    assert runner_options(defaults, {"fuse": 1, "compile": False}, 50) == {"runs": 100, "compile": False, "fuse": 1}
    assert defaults == {"runs": 100, "compile": True}  # the recipe's own dict is left as it was
