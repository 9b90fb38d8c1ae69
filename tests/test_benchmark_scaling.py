"""The scaling study's parts (experiments/research/benchmark/scaling.py): the refined mbd bar, the
log-log fit, the crossover, the writers on a synthetic result, the command line; one slow smoke
run on the tiny preset. Never asserts a time."""

from __future__ import annotations

import json

import numpy as np
import pytest

from data_tools.scenes import mbd
from experiments.research import docs_check, provenance
from experiments.research.benchmark import scaling


def _params(preset: str = "small", seed: int = 0) -> dict:
    return mbd.sample_params(np.random.default_rng(seed), preset)


def test_refinement_gives_one_two_four_eight_times_the_bar_vertices():
    counts = [mbd.bar_vertices(c) for c in scaling.SIZES.values()]
    assert counts == [615, 1224, 2440, 4914]
    assert np.allclose(np.array(counts) / 615, [1, 2, 4, 8], rtol=0.01)
    for cells, n in zip(scaling.SIZES.values(), counts):
        spec = mbd.build({**_params(), "divisions": list(cells)})
        assert len(spec.problem.x0) == n and len(spec.problem.hexes) == np.prod(cells)
        assert len(spec.obstacle_pos(0.0)) == (cells[0] + 1) * mbd.DIE_ROWS  # die along the bar
    keys = {mbd.build({**_params(), "divisions": c}).key for c in scaling.SIZES.values()}
    assert len(keys) == 4  # each mesh its own compiled system


@pytest.mark.parametrize("preset", ["small", "tiny"])
def test_build_without_divisions_is_the_presets_scene(preset):
    """No `divisions`, or the preset's own: the same scene as before the option (key, mesh,
    constraints, load path, die, contact stiffness)."""
    params = _params(preset, seed=3)
    a = mbd.build(params)
    b = mbd.build({**params, "divisions": mbd.PRESETS[preset]["divisions"]})
    assert a.key == b.key == f"mbd-{preset}" and a.num_frames == b.num_frames
    for x, y in ((a.problem.x0, b.problem.x0), (a.problem.hexes, b.problem.hexes),
                 (a.problem.fixed_dofs, b.problem.fixed_dofs), (a.obstacle_facets,
                                                                b.obstacle_facets)):
        assert np.array_equal(x, y)
    for t in (0.0, 1.0, 0.5 * a.num_frames, float(a.num_frames)):
        assert np.array_equal(a.prescribed(t), b.prescribed(t))
        assert np.array_equal(a.obstacle_pos(t), b.obstacle_pos(t))
    assert a.problem.bodies[0].stiffness == b.problem.bodies[0].stiffness
    assert mbd.divisions(params) == tuple(mbd.PRESETS[preset]["divisions"])
    # a refined bar follows the same clamp path: its clamped end's motion at the same points
    fine = mbd.build({**params, "divisions": (24, 3, 3)})
    assert fine.key != a.key and np.isclose(fine.prescribed(a.num_frames).max(),
                                            a.prescribed(a.num_frames).max())


def test_slope_fit_recovers_a_power_law_exactly():
    x = np.array([615.0, 1224.0, 2440.0, 4914.0])
    fit = scaling.fit_power_law(x, 3e-5 * x ** 1.37)
    assert fit["slope"] == pytest.approx(1.37, abs=1e-12)
    assert fit["intercept"] == pytest.approx(np.log(3e-5), abs=1e-10)
    assert np.allclose(scaling.power_law(fit, x), 3e-5 * x ** 1.37, rtol=1e-12)
    assert scaling.fit_power_law([615.0], [1.0]) is None


def _size(name: str, verts: int, fem_s: float, models: dict[str, float],
          invalid: tuple[str, ...] = ()) -> dict:
    """A synthetic size: the solver's s/step, each model's ms/step."""
    recs = [{"variant": m, "model": m.partition("@")[0], "latent": 8, "layers": 2,
             "num_params": 1234, "ms_per_step": ms, "compile_s": 1.0, "peak_mem_mb": 2.0,
             "contact_slots": 64, "data_pairs": {"mean": 10.0, "max": 12, "overflow_frames": 0},
             "rollout_pairs": {"mean": 11.0, "max": 13},
             "rollout_overflow_steps": 3 if m in invalid else 0, "rollout_finite": True,
             "valid": m not in invalid} for m, ms in models.items()]
    return {"name": name, "cells": [1, 2, 3], "bar_vertices": verts, "vertices": verts + 10,
            "description": f"bar {name}", "models": recs,
            "fem": {"seconds_per_load_step": fem_s, "cpu_seconds_per_load_step": fem_s,
                    "newton_iterations_per_step": 3.0, "lu_factorizations_per_step": 3.0,
                    "load_steps": 10, "attempt": 0, "compile_and_first_step_seconds": 5.0}}


def _sizes(verts=(600.0, 1200.0, 2400.0, 4800.0), invalid_at=None) -> list[dict]:
    """FEM 1e-6 V^1.5 s, model `a` 1e-4 V s (equal at V = 1e4, 10x at 1e6), model `b` 1e-5 V^1.5
    s (always 10x slower: equal slopes)."""
    return [_size(f"{i}x", int(v), 1e-6 * v ** 1.5,
                  {"a": 1e3 * 1e-4 * v, "b": 1e3 * 1e-5 * v ** 1.5},
                  invalid=("a",) if i == invalid_at else ())
            for i, v in enumerate(verts)]


def test_crossover_of_synthetic_power_laws():
    out = scaling.analyse(_sizes())
    assert out["fits"]["fem"]["slope"] == pytest.approx(1.5)
    assert out["fits"]["a"]["slope"] == pytest.approx(1.0)
    a = out["crossovers"]["a"]
    assert a["speedup_1x"]["bar_vertices"] == pytest.approx(1e4, rel=1e-6)
    assert a["speedup_10x"]["bar_vertices"] == pytest.approx(1e6, rel=1e-6)
    assert a["speedup_1x"]["extrapolated"] and a["speedup_1x"]["model_faster"] == "above"
    assert out["crossovers"]["b"] == {"speedup_1x": None, "speedup_10x": None}  # parallel
    inside = scaling.analyse(_sizes((2e3, 5e3, 2e4, 5e4)))["crossovers"]["a"]["speedup_1x"]
    assert inside["bar_vertices"] == pytest.approx(1e4, rel=1e-6)
    assert not inside["extrapolated"]
    # a rollout that dropped pairs is no point of the fit
    dropped = scaling.analyse(_sizes(invalid_at=1))
    assert dropped["fits"]["a"]["points"] == 3 and dropped["fits"]["b"]["points"] == 4
    assert dropped["fits"]["a"]["slope"] == pytest.approx(1.0)


def _result(sizes: list[dict]) -> dict:
    return {"schema_version": 1, "created": "2026-12-24 10:00:00 UTC", "command": "scaling test",
            "device": "CPU X, 2 cores (jax cpu)", "jax_version": "0.10.2", "backend": "cpu",
            "machine": {"cpu_count": 2, "cores": 2, "threads": "", "load_before": 1.0,
                        "load_after": 2.0},
            "options": scaling.Options()._asdict(), "sizes": sizes,
            **scaling.analyse(sizes), "provenance": provenance.record(scaling.CODE, "test")}


def test_writer_markdown_json_and_figure(tmp_path, monkeypatch):
    monkeypatch.setattr(provenance, "ROOT", tmp_path)
    result = _result(_sizes(verts=(600.0, 1200.0), invalid_at=1))
    out_json, out_md = tmp_path / "docs" / "s.json", tmp_path / "docs" / "s.md"
    out_png = tmp_path / "docs" / "figures" / "s.png"
    scaling.write_outputs(result, out_json, out_md, out_png)
    assert json.loads(out_json.read_text())["fits"] == json.loads(json.dumps(result["fits"]))
    assert out_png.stat().st_size > 0
    md = out_md.read_text()
    assert "![s/step against bar vertices, log-log, with the fitted slopes](figures/s.png)" in md
    assert md.count("### ") == 2 and "| FEM (s/load step) | 2 | 1.50 |" in md
    assert "| a | 1 | n/a | n/a | n/a | n/a |" in md  # its second size dropped pairs: no fit
    assert "| 3 steps: not a result |" in md and "2 cores usable of 2" in md
    assert "| b | 2 | 1.50 |" in md and "none (equal slopes)" in md
    scaling.main(["--report-only", "--out-json", str(out_json), "--out-md", str(out_md),
                  "--out-png", str(out_png)])
    assert out_md.read_text() == md
    # the page as docs_check renders it
    docs = tmp_path / "docs"
    scaling.write_outputs(result, tmp_path / scaling.OUT_JSON, tmp_path / scaling.OUT_MD,
                          tmp_path / scaling.OUT_PNG)
    assert docs_check.check_scaling(tmp_path) == []
    (docs / "benchmarks_scaling.md").write_text("edited\n")
    assert docs_check.check_scaling(tmp_path)[0].startswith(
        "docs/benchmarks_scaling.md: out of step with docs/benchmarks_scaling.json")


def test_quiet_output_zeroes_the_target_spread_only():
    import jax.numpy as jnp

    from maven_jax.nn import NormStats, norm_std

    stats = lambda: NormStats(jnp.float32(10.0), jnp.array([1.0, -2.0]), jnp.array([5.0, 7.0]))
    variables = {"params": {"w": jnp.ones(3)}, "norm": {"target": stats(), "edge": stats()}}
    quiet = scaling.quiet_output(variables)
    assert quiet["params"] is variables["params"] and quiet["norm"]["edge"] is \
        variables["norm"]["edge"]
    t = quiet["norm"]["target"]
    assert np.array_equal(t.mean, [1.0, -2.0]) and np.array_equal(t.m2, [0.0, 0.0])
    assert np.allclose(norm_std(t), [0.01, 0.02])  # the floor: 1 % of the mean's size
    assert np.array_equal(variables["norm"]["target"].m2, [5.0, 7.0])  # not changed in place


def test_cli(capsys):
    opts, _ = scaling.parse_args(["--quick"])
    assert (opts.sizes, opts.models) == (("1x", "2x"), ("maven@32x3", "mgn@42x3"))
    assert opts.frames is None and opts.repeats == scaling.QUICK["repeats"]
    assert opts.quiet_output and not scaling.parse_args(["--untrained-output"])[0].quiet_output
    opts, _ = scaling.parse_args(["--sizes", "4x", "--models", "mgn@8x1", "--frames", "20"])
    assert (opts.sizes, opts.models, opts.frames) == (("4x",), ("mgn@8x1",), 20)
    for bad in (["--sizes", "16x"], ["--models", "nope"], ["--frames", "1"]):
        with pytest.raises(SystemExit):
            scaling.parse_args(bad)
    err = capsys.readouterr().err
    assert "unknown size '16x'" in err and "unknown model 'nope'" in err
    with pytest.raises(SystemExit):
        scaling.parse_args(["--help"])
    assert "1x 40x4x2" in capsys.readouterr().out


@pytest.mark.slow  # solves two FEM trajectories in child processes and compiles two rollouts
def test_smoke_run_on_the_tiny_preset(tmp_path):
    opts = scaling.Options(sizes=("a", "b"), models=("mgn@8x1",), repeats=1, preset="tiny")
    out = tmp_path / "docs"
    result = scaling.run(opts, "smoke", out / "s.json", out / "s.md", out / "s.png",
                         sizes={"a": (12, 2, 2), "b": (16, 3, 2)}, progress=lambda _: None)
    assert [s["bar_vertices"] for s in result["sizes"]] == [117, 204]
    for s in result["sizes"]:
        fem, [rec] = s["fem"], s["models"]
        assert fem["load_steps"] == 10 and fem["seconds_per_load_step"] > 0
        assert fem["newton_iterations_per_step"] >= 1
        assert rec["ms_per_step"] > 0 and rec["rollout_steps"] == 9 and rec["rollout_finite"]
        assert rec["data_pairs"]["overflow_frames"] == 0  # slots sized from these frames
    assert result["fits"]["fem"]["points"] == 2
    assert json.loads((out / "s.json").read_text())["sizes"][1]["cells"] == [16, 3, 2]
    assert (out / "s.png").stat().st_size > 0
