"""``--jobs``: the four recipes with independent learners take it; it says how a recipe runs, not what, so a full
run with it is still recorded as its preset's; ``--quick`` steps in one process unless ``--jobs`` is given."""

import pytest

from auv_torchrl.training import report
from auv_torchrl.training.cli import apply_preset, parse_args, select_preset

RECIPES = ("cartpole", "cable_tracking_sim", "mountain_car", "two_step")


@pytest.mark.parametrize("name", RECIPES)
def test_jobs_flag_keeps_a_full_run_and_quick_runs_in_one_process(load_recipe, name):
    recipe = load_recipe(name)

    def args(*argv):
        return select_preset(apply_preset(parse_args(recipe.Args, list(argv)), recipe.QUICK), recipe.PRESETS)

    assert args().jobs == 0 and report.is_full_run(args())  # 0: the machine's cores (parallel.resolve_jobs)
    full = args("--jobs", "2")
    assert full.jobs == 2 and report.is_full_run(full)
    assert not report.is_full_run(args("--jobs", "2", "--runs", "5"))  # what runs still counts
    assert args("--quick").jobs == 1 and args("--quick", "--jobs", "2").jobs == 2
