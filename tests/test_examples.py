"""examples/example_rollout.py runs end to end (state → π → step → render → .rrd) in headless mode."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _example(name: str):
    """Load ``examples/<name>.py`` as a module (in this process: it shares the loaded Newton/Warp modules)."""
    spec = importlib.util.spec_from_file_location(f"examples_{name}", REPO / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_rollout_headless_writes_a_recording(tmp_path, capsys):
    from wamwarp.viz.rerun_log import recording_entities

    out = tmp_path / "r.rrd"
    assert _example("example_rollout").main(["--headless", "--out", str(out), "--size", "96x40", "--h", "2"]) == 0
    printed = capsys.readouterr().out
    assert "frame 7 → 9:" in printed and "objects" in printed
    ents = recording_entities(out)
    assert {"/world/static", "/world/cameras/predicted", "/images/wamwarp"} <= set(ents)
    assert any(e.startswith("/world/objects/") for e in ents)


def test_examples_do_not_edit_sys_path():
    """Examples import the installed package (editable install), never a patched sys.path."""
    for f in sorted((REPO / "examples").glob("*.py")):
        assert "sys.path.insert" not in f.read_text(), f


def test_bench_world_model_stages_widths_and_torch_twin(capsys):
    bench = _example("bench_world_model")
    assert bench.main(["--splats", "400", "--repeats", "1", "--stages", "--compare-torch"]) == 0
    printed = capsys.readouterr().out
    for line in ("layers: edge kernel", "layers: node MLPs", "graph: kNN", "total", "torch twin", "per step"):
        assert line in printed, line
    assert bench.main(["--splats", "300", "--repeats", "1", "--attn-hidden", "8", "--swiglu-hidden", "64",
                       "--appearance-hidden", "8"]) == 0
    assert "attn_hidden 8, swiglu_hidden 64, appearance_hidden 8" in capsys.readouterr().out
    for flag, bad in (("--attn-hidden", "33"), ("--attn-hidden", "0"), ("--swiglu-hidden", "0"),
                      ("--appearance-hidden", "0"), ("--appearance-hidden", "33")):
        with pytest.raises(SystemExit):
            bench.main(["--splats", "300", flag, bad])
        assert flag in capsys.readouterr().err


def test_bench_raster_machine_capacity_reference():
    """bench_raster's same-run reference for the 2-thread speed-up: two independent 1-thread calls at once (the
    slower of the two counts), capacity = 2·t₁ / t_both, the split's share = (t₁ / t₂) / capacity. Fed calls that
    report fixed seconds, so the figures are exact: a capacity from the sum of the pair (not the slower one) or a
    share against 2 instead of the measured capacity would read differently."""
    bench = _example("bench_raster")
    calls = {"one": 0, "other": 0, "two": 0}

    def report(name, seconds):
        def fn():
            calls[name] += 1
            return seconds
        return fn

    out = bench._machine_capacity(report("one", 0.100), report("other", 0.125), report("two", 0.0625), triples=4)
    assert out["capacity_median"] == 1.6 and out["capacity_min_max"] == [1.6, 1.6]  # 2·0.100 / max(0.100, 0.125)
    assert out["triples_with_capacity_at_least_1_7"] == 0
    assert out["speedup_median"] == 1.6 and out["share_of_capacity_median"] == 1.0
    assert (out["ms_1thread_alone"], out["ms_two_1thread_at_once"], out["ms_2threads"]) == (100.0, 125.0, 62.5)
    # warm-up + per triple an untimed and a timed call of each kind; one() also runs inside each pair
    assert calls == {"one": 1 + 1 + 2 * 4 + 2 * 4, "other": 1 + 2 * 4, "two": 1 + 2 * 4}
