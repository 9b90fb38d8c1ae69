"""Smoke test of the benchmark harness and the speed-vs-error report: JSON schema, Markdown,
FLOP counting against analytic and unrolled references, scene sizes. Never asserts a time."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import input_pipeline as ip
from experiments import rollouts
from experiments.configs import DATASETS, get_config
from experiments.device import device_name
from experiments.research import pareto
from experiments.research.benchmark import __main__ as cli
from experiments.research.benchmark import records, report, scenes, timing
from maven_jax import data
from maven_jax.mesh import build_topology
from maven_jax.models import REGISTRY
from maven_jax.simulator import Simulator, model_config

TINY = dict(cells=(1, 2, 3), size=(2.0, 6.0, 15.0))


def _positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


@pytest.mark.slow  # times, trains and profiles a model: no slow command for the conftest rule
def test_smoke_run_writes_every_record_field(tmp_path):
    opts = records.Options(jobs=(("mgn", "mbd"),), rollout_steps=2, repeats=1,
                         train_steps=1, fem_steps=0, latent=8, layers=2)
    out_json, out_md = tmp_path / "b.json", tmp_path / "b.md"
    result = records.run(opts, out_json, out_md, "smoke",
                       scenes={"mbd": scenes.mbd_scene(opts.rollout_steps + 2, **TINY)})
    stored = json.loads(out_json.read_text())
    assert stored["records"] == json.loads(json.dumps(report._jsonable(result["records"])))
    assert [(r["model"], r["scene"]) for r in stored["records"]] == [("mgn", "mbd")]
    rec = stored["records"][0]
    assert set(records.RECORD_KEYS) <= set(rec)
    for key in ("ms_per_step", "compile_s", "peak_mem_mb", "gflops_per_step", "achieved_gflops",
                "matmul_gflops", "train_steps_per_s"):
        assert _positive(rec[key]), key
    # one rollout timed right after one probe: the share is that pair's ratio
    assert rec["matmul_fraction"] == pytest.approx(rec["achieved_gflops"] / rec["matmul_gflops"])
    assert rec["device"] == stored["device"] and rec["device"]
    assert rec["fem_s_per_step"] is None and rec["speedup_vs_fem"] is None
    assert (rec["latent"], rec["layers"]) == (8, 2)
    assert rec["achieved_gflops"] == pytest.approx(rec["gflops_per_step"]
                                                   / (rec["ms_per_step"] / 1e3))
    assert set(rec["split_ms"]) == {"geometry", "contact", "message_passing"}
    assert rec["rollout_finite"] is True
    md = out_md.read_text()
    assert "this run is on the CPU" in md and "`smoke`" in md
    assert "docs/stability.md" in md and "train steps/s (batch 8)" in md
    assert md.count("| mgn | mbd |") == 2  # the main table and the split table


@pytest.mark.slow  # five step compilations: no slow command for the conftest rule to see
def test_step_flops_of_a_uniform_stack_are_linear_in_depth_and_exceed_the_looped_count():
    """A second method for MGN's identical layers: F(3) = F(1) + 2 (F(2) - F(1)); XLA counts the
    body of a scan's loop once, so a step whose scan loops over its layers (`scan_unroll=1`)
    counts less, and one without a loop (the default) counts them all."""
    spec = scenes.data_spec("mbd")
    ep = scenes.episode(scenes.mbd_scene(4, **TINY), spec)
    flops = {n: timing.step_flops(Simulator(model_config("mgn", latent=8, layers=n), spec), ep)
             for n in (1, 2, 3)}
    assert flops[3] == pytest.approx(flops[1] + 2 * (flops[2] - flops[1]), rel=1e-6)
    assert flops[2] > flops[1] > 0
    counted = {}
    for unroll in (1, 0):
        sim = Simulator(model_config("mgn", latent=8, layers=3, scan_unroll=unroll), spec)
        variables = scenes.init_variables(sim, ep)
        state = rollouts.initial_state(ep)
        counted[unroll] = timing.compile_fn(sim.step, variables, ep.scene, state,
                                            ep.world_pos[2]).flops
    assert counted[1] < flops[3]  # the reason step_flops unrolls
    assert counted[0] == pytest.approx(flops[3], rel=1e-6)


def test_cost_and_memory_analysis_of_a_matmul_match_the_analytic_values():
    m, k, n = 64, 48, 32
    a, w = jnp.ones((m, k), jnp.float32), jnp.ones((k, n), jnp.float32)
    c = timing.compile_fn(lambda a, w: a @ w, a, w)
    assert c.flops == 2 * m * k * n
    assert c.peak_mem_mb * 2**20 >= 4 * (m * k + k * n + m * n)
    assert np.allclose(c.fn(a, w), k)


@pytest.mark.parametrize("name", list(scenes.SCENES))
def test_paper_size_scenes(name):
    """Sizes of the paper's datasets, valid trajectories, two or more bodies."""
    scene = scenes.SCENES[name](3)
    traj = data.validate_trajectory(scene.traj, name)
    num_v = traj["mesh_pos"].shape[0]
    topo = build_topology(traj["cells_tet"], traj["cells_hex"], traj["obstacle_facets"], num_v)
    kinematic = traj["node_type"] == data.NodeType.OBSTACLE
    if name == "mbd":  # 615 bar + 205 die vertices, 320 hexes, 1,368 facets
        assert (num_v - kinematic.sum(), kinematic.sum()) == (615, 205)
        assert (len(traj["cells_hex"]), topo.num_facets) == (320, 1368)
    elif name == "dp":
        assert 950 <= num_v - kinematic.sum() <= 1100 and len(traj["cells_tet"]) > 0
    else:
        assert 1350 <= num_v <= 1450 and len(traj["cells_tet"]) > 0
    assert topo.vertex_body.max() >= 1
    assert np.isfinite(traj["world_pos"]).all()


def test_cli_jobs_and_unknown_model(capsys):
    opts, _ = cli.parse_args(["--models", "maven,mgn@32x3", "--scenes", "mbd,cg", "--quick"])
    assert opts.jobs == (("maven", "mbd"), ("mgn@32x3", "mbd"), ("maven", "cg"), ("mgn@32x3", "cg"))
    assert opts.rollout_steps == cli.QUICK["rollout_steps"]
    assert records.parse_model("mgn@32x3") == ("mgn", (32, 3))
    with pytest.raises(SystemExit):
        cli.parse_args(["--models", "maven,nope"])
    err = capsys.readouterr().err
    assert "unknown model 'nope'" in err and "maven, mgn" in err


def test_quick_times_every_model_of_the_papers_table_at_paper_size_on_mbd():
    on_mbd = {m for m, s in cli.QUICK["jobs"] if s == "mbd"}
    assert set(report.PAPER_MS) <= on_mbd and set(report.PAPER_MS) <= set(REGISTRY)
    assert all(set(v) == set(scenes.SCENES) for v in report.PAPER_MS.values())


def test_device_name_names_the_backend_and_counts_several_devices():
    name, n = device_name(), len(jax.local_devices())
    assert name.startswith("CPU ") == (jax.default_backend() == "cpu")
    assert (f", {n} devices)" in name) == (n > 1)


def test_bench_spec_is_the_configs_spec():
    spec = scenes.data_spec("mbd")
    assert spec == ip.data_spec(get_config("mbd"), ("stress", "peeq"))
    assert (spec.fields, spec.r_facet) == (DATASETS["mbd"]["fields"], DATASETS["mbd"]["r_facet"])


def _write_run(root, name, model, latent, ms, rmse):
    run = root / name
    run.mkdir(parents=True)
    metrics = {"dataset": "mbd", "model": model, "num_params": 1000 * latent,
               "rmse_50": {"pos": rmse / 2}, "rmse_all": {"pos": rmse}, "ms_per_step": ms,
               "device": "cpu (1 device)", "preset": "small"}
    (run / "metrics.json").write_text(json.dumps(metrics))
    (run / "config.json").write_text(json.dumps({"model": {"latent": latent, "layers": 2},
                                                 "train": {"steps": 10}}))
    return run


def test_pareto_front_table_and_plot_from_run_metrics(tmp_path):
    runs = [_write_run(tmp_path / "runs", *a) for a in
            [("a", "maven", 16, 10.0, 5.0), ("b", "maven", 32, 20.0, 3.0),
             ("c", "mgn", 32, 25.0, 4.0), ("d", "maven", 64, 40.0, 3.0)]]
    out = tmp_path / "docs"
    paths = pareto.main([*map(str, runs), "--out", str(out)])
    points = json.loads(paths["json"].read_text())["points"]
    # brute force: a point is dominated if another is no worse in both and better in one
    xy = [(p["ms_per_step"], p["rmse_all_pos"]) for p in points]
    brute = [not any(q[0] <= p[0] and q[1] <= p[1] and q != p for q in xy) for p in xy]
    assert [p["front"] for p in points] == brute == [True, True, False, False]
    assert paths["png"].stat().st_size > 0
    table = paths["md"].read_text()
    assert table.count("| mbd |") == 4 and "16 x 2" in table
    again = tmp_path / "again"
    pareto.main(["--from", str(paths["json"]), "--out", str(again)])
    assert (again / "pareto.md").read_text() == table


def test_targets_state_the_step_budget_and_the_flop_floor():
    rec = {"model": "maven", "variant": "maven", "scene": "mbd", "matmul_fraction": 0.4,
           "speedup_vs_fem": 0.8, "fem_s_per_step": 0.08, "gflops_per_step": 6.0,
           "matmul_gflops": 150.0, "ms_per_step": 1.5}
    t = records.targets([rec])
    assert t["maven_mbd_budget_ms"] == pytest.approx(8.0)  # 10x faster than 80 ms
    assert t["maven_mbd_flop_floor_ms"] == pytest.approx(40.0)  # 6 GFLOP at 150 GFLOP/s
    lines = report.target_lines(t)
    assert "- Speed-up over the ground-truth solver per step: 0.8x (target >= 10x: not met)." \
        in lines
    assert any("<= 8.00 ms/step" in ln and "at least 40.00 ms" in ln
               and "no implementation reaches 10x" in ln for ln in lines)
    small = records.targets([{**rec, "gflops_per_step": 0.6}])
    assert small["maven_mbd_flop_floor_ms"] == pytest.approx(4.0)
    assert "possible in principle" in report.target_lines(small)[-1]
    assert records.targets([{**rec, "variant": "mgn"}]) == {}
    on_gpu = {"backend": "gpu", "device": "X (gpu)", "targets": t}
    assert report.gpu_lines(on_gpu)[-1] == "MAVEN on mbd: 1.50 ms/step (target <= 2: met)."
    on_cpu = report.gpu_lines({**on_gpu, "backend": "cpu"})
    assert "this run is on the CPU" in on_cpu[0] and on_cpu[-1].endswith("<= 2 ms/step.")
    both = records.targets([rec, {**rec, "variant": "maven@32x3", "speedup_vs_fem": 14.0},
                          {**rec, "model": "mgn", "variant": "mgn", "speedup_vs_fem": 20.0}])
    assert both["maven_mbd_speedups"] == {"maven": 0.8, "maven@32x3": 14.0}
    assert report.target_lines(both)[-1].startswith("- Smaller MAVEN on the same scene: "
                                                   "maven@32x3 14.0x (met)")


def _study_run(dataset, model, variant, seed, pos50, fit=False, dropped=None):
    return {"model": model, "dataset": dataset, "seed": seed, "scripted_fit": fit,
            "variant": variant, "rmse_50": {"pos": pos50}, "rmse_all": {"pos": 4 * pos50},
            "contact_overflow_steps": dropped}


def test_speed_against_error_reads_the_rows_error_rows_names(tmp_path):
    """Per family the first study row of `ERROR_ROWS` with runs: dp's `recipe` re-run before
    the default recipe's row, cg's default recipe while it has no re-run; the speed-up is the
    solver's s/step over the model's."""
    rec = lambda variant, scene, ms: {"variant": variant, "scene": scene, "ms_per_step": ms,
                                      "contact_overflow_steps": 0}
    result = {"fem": {"dp": {"s_per_step": 0.05, "note": ""}, "cg": {"s_per_step": 0.04,
                                                                     "note": ""}},
              "records": [rec("maven@32x3", "dp", 5.0), rec("mgn@42x3", "dp", 4.0),
                          rec("maven@32x3", "cg", 8.0)]}
    study = {"runs": [*[_study_run("dp", "maven", "noise01mm", s, 3.0) for s in range(3)],
                      _study_run("dp", "maven", "recipe", 0, 2.0, dropped=0),
                      _study_run("dp", "maven", "recipe", 1, 2.2, dropped=0),
                      *[_study_run("dp", "mgn", "noise01mm", s, 2.5, dropped=[0, 5, 0][s])
                        for s in range(3)],
                      *[_study_run("cg", "maven", "noise005mm", s, 1.0 + s) for s in range(3)]],
             "constant_velocity": {"dp": {"rmse_50": {"pos": 3.59}, "rmse_all": {"pos": 8.43}},
                                   "cg": {"rmse_50": {"pos": 2.59}, "rmse_all": {"pos": 4.9}}},
             "provenance": {"commit": "abcdef0123"}}
    lines = report.speed_error_lines(result, study)
    rows = {tuple(c.strip() for c in ln.split("|")[1:3]): ln for ln in lines
            if ln.startswith(("| dp |", "| cg |"))}
    assert set(rows) == {("dp", "maven@32x3"), ("dp", "mgn@42x3"), ("cg", "maven@32x3"),
                         ("cg", "mgn@42x3")}
    assert rows["dp", "maven@32x3"] == ("| dp | maven@32x3 | 5.00 | 0.050 | 10.0 | "
                                        "`maven+recipe` | 2 | 2.10 ± 0.14 | 8.40 ± 0.57 "
                                        "| 3.59 / 8.43 | none |")
    assert "| `mgn+noise01mm` | 3 |" in rows["dp", "mgn@42x3"]
    assert "5 steps in 1 of 3 runs: not a result" in rows["dp", "mgn@42x3"]
    assert rows["cg", "maven@32x3"].endswith("| `maven+noise005mm` | 3 | 2.00 ± 1.00 | "
                                             "8.00 ± 4.00 | 2.59 / 4.90 | not recorded |")
    assert "| cg | mgn@42x3 | n/a | 0.040 | n/a | none of `mgn+recipe`, `mgn+noise005mm` | 0 |" \
        in rows["cg", "mgn@42x3"]
    assert "(commit `abcdef0`)" in lines[2]
    assert report.speed_error_lines(result, None)[-1].startswith("No `docs/study.json`")
    # the writer reads the study beside the page; --report-only renders the same page again
    bench = {"created": "now", "command": "test", "device": "CPU", "jax_version": "0",
             "backend": "cpu", "options": {"train_batch": 8}, "matmul_gflops": {"p": 1.0},
             "matmul_limit_probe": "p", "targets": {}, **result, "records": []}
    (tmp_path / "study.json").write_text(json.dumps(study))
    report.write_outputs(bench, tmp_path / "b.json", tmp_path / "b.md")
    page = (tmp_path / "b.md").read_text()
    assert "| dp | maven@32x3 | n/a | 0.050 | n/a | `maven+recipe` | 2 |" in page
    assert "[benchmarks_scaling.md](benchmarks_scaling.md)" in page
    (tmp_path / "b.md").unlink()
    cli.main(["--report-only", "--out-json", str(tmp_path / "b.json"),
              "--out-md", str(tmp_path / "b.md")])
    assert (tmp_path / "b.md").read_text() == page


def test_the_default_jobs_time_both_defaults_on_every_family():
    for jobs in (records.Options().jobs, cli.QUICK["jobs"]):
        assert {(m, s) for m in ("maven@32x3", "mgn@42x3") for s in scenes.SCENES} <= set(jobs)
    assert set(report.ERROR_ROWS) == set(scenes.SCENES)
    assert all(set(v) == {"maven@32x3", "mgn@42x3"} for v in report.ERROR_ROWS.values())
