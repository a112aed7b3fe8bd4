"""benchmarks/compile_time.py: the inductor settings it passes to its fresh processes, and the g++ calls it records
(a C++ build timed without being changed)."""

import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
spec = importlib.util.spec_from_file_location("bench_compile_time", BENCH / "compile_time.py")
compile_time = importlib.util.module_from_spec(spec)
spec.loader.exec_module(compile_time)


def test_config_items_are_json_values_or_strings_and_round_trip_to_the_child():
    config = compile_time._parse_config(["cpp.vec_isa_ok=true", "compile_threads=1", "cpp.cxx=g++"])
    assert config == {"cpp.vec_isa_ok": True, "compile_threads": 1, "cpp.cxx": "g++"}
    assert compile_time._parse_config(compile_time._config_args(config)) == config
    with pytest.raises(ValueError, match="config: expected KEY=VALUE"):
        compile_time._parse_config(["compile_threads"])


def test_every_case_names_a_recipe_learner():
    import sys

    sys.path.insert(0, str(BENCH.parent / "recipes"))
    for case in compile_time.CASES:
        module, learner = case.split("/")
        recipe = importlib.import_module(module)
        names = getattr(recipe, "LEARNERS", None) or getattr(recipe, "APPROXIMATORS", None)
        names = names or tuple(recipe.STEP1_LEARNERS)
        assert learner in names, case


def test_recorded_builds_run_the_command_unchanged(tmp_path):
    """A real g++ call through inductor's builder: the library it builds loads, and the record names its kind."""
    import ctypes

    from torch._inductor import cpp_builder

    run = cpp_builder.run_compile_cmd
    try:
        builds = compile_time._trace_builds()
        src = tmp_path / "k.cpp"
        src.write_text('extern "C" int answer() { return 42; }\n')
        builder = cpp_builder.CppBuilder("k", [str(src)], cpp_builder.CppOptions(), str(tmp_path))
        builder.build()
    finally:
        cpp_builder.run_compile_cmd = run
    lib = ctypes.CDLL(builder.get_target_file_path())
    assert lib.answer() == 42
    assert [b["kind"] for b in builds] == ["so"] and builds[0]["target"] == "k.so" and builds[0]["s"] > 0
