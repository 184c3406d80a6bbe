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
