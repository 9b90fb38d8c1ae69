"""Choosing checkpoints by validation rollout, the wall-clock budget, evaluation on another
dataset folder, and the seeded study (`experiments.research.study`), on the tiny generated
dataset of `tests/test_train.py`'s reference run."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, run_train, train_env

from data_tools.generate import generate
from experiments import layout
from experiments.checkpoint import Checkpointer
from experiments.configs import DEFAULTS, SCRIPTED_FIT
from experiments.research import provenance, study

STUDIES = {"mbd": {"commands": ["python -m experiments.research.study ..."], "preset": "small",
                   "steps": 10}}


def _record(model: str, seed: int, pos50: float, pos_all: float) -> dict:
    return {"model": model, "dataset": "mbd", "seed": seed, "preset": "small", "latent": 32,
            "layers": 3, "num_params": 1000, "train_steps": 10, "train_minutes": 1.0 + seed,
            "ms_per_step": 5.0, "rmse_50": {"pos": pos50}, "rmse_all": {"pos": pos_all},
            "baseline_rmse_50": {"pos": 100.0}, "baseline_rmse_all": {"pos": 400.0},
            "num_trajectories": 12, "device": "cpu (1 device)",
            "curve": [[0.5, 300.0], [1.0, 200.0]]}


def test_study_report_gives_mean_and_sample_std_over_seeds(tmp_path):
    fit = dict(_record("maven", 0, 20.0, 60.0), scripted_fit=True)  # a row of its own
    # the scripted-fit predictor, from the first record that has it (older files do not)
    newer = dict(_record("maven", 1, 60.0, 300.0), scripted_fit_rmse_50={"pos": 30.0},
                 scripted_fit_rmse_all={"pos": 800.0}, scripted_fit_rmse_50_std={"pos": 3.0},
                 scripted_fit_rmse_all_std={"pos": 8.0})
    records = [fit, _record("mgn", 0, 80.0, 500.0), _record("maven", 0, 40.0, 100.0), newer]
    study.write_report(records, tmp_path, STUDIES)
    page = (tmp_path / "study.md").read_text()
    family = page[page.index("## mbd"):]
    rows = [line.split(" | ")[0] for line in family.splitlines() if line.startswith("| m")][1:]
    assert rows == ["| maven", "| maven+fit", "| mgn"]  # registry order, without the fit first
    assert "| maven | 2 | 32 x 3 | 1,000 | 5.0 ± 0.0 | 1.5 ± 0.7 | 50.0 ± 14.1 | 200.0 ± 141.4 |" \
        in page
    assert "| maven+fit | 1 | 32 x 3 | 1,000 | 5.0 | 1.0 | 20.0 | 60.0 |" in page
    assert "Rows marked `+fit` come from `--scripted-fit on`" in page
    assert "| mgn | 1 | 32 x 3 | 1,000 | 5.0 | 1.0 | 80.0 | 500.0 |" in page  # no spread of one
    assert "| constant velocity | - | - | 0 | - | - | 100.0 | 400.0 |" in page
    assert ("| scripted fit alone | - | - | 0 | - | - | 30.0 (± 3.0 over scenes) | "
            "800.0 (± 8.0 over scenes) |") in page
    assert "**Incomplete**: maven, maven+fit, mgn have fewer than 3 seeds" in page
    # against the better predictor per horizon: the fit's 30 over 50 steps, constant velocity's
    # 400 over the whole rollout
    assert "- maven: 50 steps 1.67, whole rollout 0.50 (does not earn its keep)" in page
    assert "- maven+fit: 50 steps 0.67, whole rollout 0.15 (earns its keep)" in page
    saved = json.loads((tmp_path / "study.json").read_text())
    assert set(saved) == {"runs", "constant_velocity", "model_free", "studies", "provenance"}
    assert saved["provenance"]["code"] == {"patterns": list(study.CODE),
                                           "sha256": provenance.code_hash(study.CODE)}
    assert saved["studies"] == STUDIES
    cv = {"rmse_50": {"pos": 100.0}, "rmse_all": {"pos": 400.0}}
    assert saved["constant_velocity"] == {"mbd": cv}
    assert saved["model_free"] == {"mbd": {"constant_velocity": cv, "scripted_fit": {
        "rmse_50": {"pos": 30.0}, "rmse_all": {"pos": 800.0}, "rmse_50_std": {"pos": 3.0},
        "rmse_all_std": {"pos": 8.0}}}}
    assert {k for r in saved["runs"] for k in r} == {
        "model", "dataset", "seed", "latent", "layers", "num_params", "train_steps",
        "train_minutes", "ms_per_step", "rmse_50", "rmse_all", "scripted_fit", "variant",
        "contact_capacity", "contact_overflow_steps", "contact_overflow_pairs"}
    assert [r["scripted_fit"] for r in saved["runs"]] == [True, False, False, False]
    assert (tmp_path / "study_curve.png").stat().st_size > 0


def test_families_side_by_side_take_the_best_validated_row_with_three_seeds(tmp_path):
    """The Table 1 layout: per model and family the row with >= 3 seeds and the lowest mean
    validation score (not the lowest test error), the model-free rows, the paper's numbers."""
    def rec(dataset, model, seed, pos50, score, variant="", fields=None):
        r = dict(_record(model, seed, pos50, 2 * pos50), dataset=dataset, variant=variant,
                 overrides=[f"data.noise_std={variant}"] if variant else [],
                 score_curve=[[10, score + 1.0], [20, score]],
                 scripted_fit_rmse_50={"pos": 90.0}, scripted_fit_rmse_all={"pos": 300.0})
        for key in ("rmse_50", "rmse_all", "baseline_rmse_50", "baseline_rmse_all",
                    "scripted_fit_rmse_50", "scripted_fit_rmse_all"):
            r[key] = {**r[key], **(fields or {})}
        return r
    records = ([rec("dp", "maven", s, 10.0 + s, 0.5, "n1", {"stress": 7.0}) for s in range(3)]
               + [rec("dp", "maven", s, 1.0, 0.9, "n2", {"stress": 1.0}) for s in range(3)]
               + [rec("dp", "maven", 0, 0.1, 0.1, "n3", {"stress": 1.0})]  # one seed only
               + [rec("mbd", "mgn", s, 30.0 + 2 * s, 0.7) for s in range(3)]
               + [dict(rec("mbd", "maven", s, 5.0, 0.1), score_curve=None) for s in range(3)])
    studies = {"mbd": STUDIES["mbd"], "dp": dict(STUDIES["mbd"], steps=20)}
    chosen = study.table1_rows(records)
    assert {m: {d: row for d, (row, _) in f.items()} for m, f in chosen.items()} == {
        "mgn": {"mbd": "mgn"}, "maven": {"dp": "maven+n1"}}  # n2 tests better, n1 validates
    study.write_report(records, tmp_path, studies)
    page = (tmp_path / "study.md").read_text()
    table = page[page.index("| model | rollout | cg pos | dp pos | dp stress | mbd pos"):]
    assert "| maven | 50 |  | 11.0 ± 1.0 | 7.00 ± 0.00 |  |  |  |" in table
    assert "| mgn | ALL |  |  |  | 64.0 ± 4.0 |  |  |" in table
    assert "| constant velocity | 50 |  | 100 | 7.00 | 100 |  |  |" in table
    assert "| scripted fit alone | ALL |  | 300 | 7.00 | 300 |  |  |" in table
    assert ("| paper: maven | 50 | 5.21 ± 0.0056 | 13.78 ± 0.17 | 21,657,348 ± 170,228 | "
            "276.73 ± 44.46 | ") in table
    assert "Rows chosen: mgn: mbd `mgn`; maven: dp `maven+n1`." in page
    assert page.index("## mbd: 10 training steps") < page.index("## dp: 10 training steps")
    assert json.loads((tmp_path / "study.json").read_text())["studies"] == studies


def test_the_page_opens_with_each_familys_default_row_and_its_command(tmp_path):
    """The first screen: per family the row of DEFAULT_ROWS, its mean ± std next to the better
    model-free predictor (named; both when they tie), the recorded study command that trained
    it (its model, variant and fit), the commit its runs recorded; a family without the row
    says so."""
    def rec(dataset, seed, pos50, variant, fit, commit=None):
        return dict(_record("maven", seed, pos50, 2 * pos50), dataset=dataset, variant=variant,
                    overrides=["a=1"], scripted_fit=fit, scripted_fit_rmse_50={"pos": 50.0},
                    scripted_fit_rmse_all={"pos": 400.0}, command=f"train {dataset}",
                    provenance={"commit": commit} if commit else None)
    records = ([rec("mbd", s, 30.0 + 10 * s, "base", True, "abcdef0123") for s in range(3)]
               + [rec("mbd", 0, 1.0, "other", True)] + [rec("dp", 0, 80.0, "recipe", False)])
    studies = {"mbd": dict(STUDIES["mbd"], commands=[
        "python -m experiments.research.study --dataset mbd --models maven --scripted-fit off "
        "--variant base --overrides a=1",  # without the fit: another row
        "python -m experiments.research.study --dataset mbd --models mgn,maven --scripted-fit on "
        "--variant base --overrides a=1"]),
        "dp": dict(STUDIES["mbd"], commands=[]), "cg": dict(STUDIES["mbd"], commands=[])}
    study.write_report(records, tmp_path, studies)
    page = (tmp_path / "study.md").read_text()
    first = page[:page.index("## MAVEN against MGN at one recipe")]
    assert "| mbd | `maven+fit+base` | 3 | 40.0 ± 10.0 | 80.0 ± 20.0 | 50.0 (scripted fit " \
           "alone) / 400 (constant velocity = scripted fit alone) | 0.80 / 0.20 | `abcdef0` |" \
           in first
    assert "| dp | `maven+recipe` | 1 | 80.0 | 160 | 50.0 (scripted fit alone) / 400 " \
           "(constant velocity = scripted fit alone) | 1.60 / 0.40 | not recorded |" in first
    assert "| cg | `maven+recipe`: no runs yet |" in first
    assert "\n" + studies["mbd"]["commands"][1] + "\ntrain dp\n```" in first
    assert len(first.splitlines()) < 40
    for dataset, row in study.DEFAULT_ROWS.items():  # the configs' model and inputs
        assert row.startswith(study.label(DEFAULTS["model"], SCRIPTED_FIT[dataset]) + "+")


def test_paired_comparison_over_seeds_and_trajectories(tmp_path):
    """maven vs mgn paired by (seed, trajectory): wins counted and the geometric-mean ratio,
    only over seeds both have; a non-finite rollout (None) drops its pair."""
    def rec(model, seed, per):
        return dict(_record(model, seed, 50.0, float(np.mean([p for p in per if p]))),
                    per_trajectory_pos_all=per)
    maven = [rec("maven", 0, [100.0, 400.0]), rec("maven", 1, [200.0, None]),
             rec("maven", 2, [1.0, 1.0])]
    mgn = [rec("mgn", 0, [200.0, 100.0]), rec("mgn", 1, [800.0, 50.0])]
    wins, n, ratio = study.paired(maven, mgn)
    # pairs: (100, 200), (400, 100), (200, 800); seed 2 has no mgn run, (None, 50) is dropped
    assert (wins, n) == (2, 3)
    assert ratio == pytest.approx((0.5 * 4.0 * 0.25) ** (1 / 3))
    assert study.paired(maven, [rec("mgn", 5, [1.0, 1.0])]) is None
    study.write_report(maven + mgn, tmp_path, STUDIES)
    page = (tmp_path / "study.md").read_text()
    assert f"- mgn: lower in 2 of 3 pairs, ratio {ratio:.2f}" in page
    assert "maven+fit against" not in page  # no fit rows, no second comparison
    fits = [dict(r, model=r["model"], scripted_fit=True) for r in maven[:1] + mgn[:1]]
    study.write_report(maven + mgn + fits, tmp_path, STUDIES)
    page = (tmp_path / "study.md").read_text()
    with_fit = page[page.index("maven+fit against each model with the fit"):]
    assert "- mgn+fit: lower in 1 of 2 pairs, ratio 1.41" in with_fit  # (100, 200), (400, 100)
    assert "- mgn: lower" not in with_fit


def test_maven_against_mgn_takes_each_familys_recipe_rows(tmp_path):
    """Per family the `maven<suffix>` and `mgn<suffix>` rows of RECIPE_ROWS: seeds, parameters,
    mean ± std, MAVEN / MGN of the means on both horizons, the paired comparison; a family with
    one of the two says so; rows of other variants are not taken."""
    suffix = study.RECIPE_ROWS["mbd"]
    variant, fit = suffix.removeprefix("+fit").lstrip("+"), suffix.startswith("+fit")

    def rec(model, seed, pos50, pos_all, params, variant=variant):
        return dict(_record(model, seed, pos50, pos_all), variant=variant, overrides=["a=1"],
                    scripted_fit=fit, num_params=params, per_trajectory_pos_all=[pos_all])
    records = ([rec("maven", s, 10.0 + s, 40.0 + 2 * s, 900) for s in range(3)]
               + [rec("mgn", s, 20.0, 50.0 - 10 * s, 950) for s in range(3)]
               + [rec("mgn", 0, 1.0, 1.0, 950, variant="other")])
    section = "\n".join(study.recipe_section(records, {"mbd": {}, "dp": {}}))
    # means: maven 11 / 42, mgn 20 / 40; paired (40, 50), (42, 40), (44, 30): 1 lower
    ratio = ((40 / 50) * (42 / 40) * (44 / 30)) ** (1 / 3)
    assert (f"| mbd | `maven{suffix}` | 0, 1, 2 | 900 | 11.0 ± 1.0 | 42.0 ± 2.0 | 0.55 / 1.05 | "
            f"1 of 3, {ratio:.2f} |") in section
    assert f"|  | `mgn{suffix}` | 0, 1, 2 | 950 | 20.0 ± 0.0 | 40.0 ± 10.0 |  |  |" in section
    assert "| dp | `maven+recipe`, `mgn+recipe`: not both trained yet |" in section


def test_runs_beyond_the_budget_draw_the_recipe_rows_longer_curves(tmp_path):
    """Only the recipe rows' runs with more steps than the family's budget are long runs; each
    is listed beside the same row and seed at the budget, with its lowest validation error and
    where, its test errors and MAVEN / MGN at the same budget, and drawn."""
    def rec(model, steps, seed, pos50, pos_all, valid, variant="recipe"):
        checkpoints = range(steps // len(valid), steps + 1, steps // len(valid))
        return dict(_record(model, seed, pos50, pos_all), dataset="dp", train_steps=steps,
                    variant=variant, overrides=["a=1"],
                    curve=[[0.1 * k, v] for k, v in enumerate(valid)],
                    score_curve=[[s, 0.5] for s in checkpoints])
    budget = [rec("maven", 10, 0, 3.0, 6.0, [9.0, 5.0]), rec("mgn", 10, 0, 2.0, 4.0, [8.0, 4.0]),
              rec("maven", 10, 1, 1.0, 1.0, [1.0, 1.0])]
    long = [rec("maven", 40, 0, 1.5, 3.0, [9.0, 2.0, 2.5, 3.0]),
            rec("mgn", 40, 0, 2.0, 6.0, [8.0, 4.0, 3.0, 3.5])]
    results = tmp_path / "study"
    results.mkdir()
    for r in [*budget, *long, rec("mgn", 40, 0, 1.0, 1.0, [1.0, 1.0], variant="other")]:
        name = study.run_name("dp", r["model"], "small", r["train_steps"], r["seed"], False,
                              r["variant"])
        (results / f"{name}.json").write_text(json.dumps(r))
    studies = {"dp": {"commands": [], "preset": "small", "steps": 10}}
    found = study.long_records(results, studies)
    assert [(r["model"], r["train_steps"]) for r in found] == [("maven", 40), ("mgn", 40)]
    assert study.step_curve(found[0]) == [(10, 9.0), (20, 2.0), (30, 2.5), (40, 3.0)]
    section = "\n".join(study.long_section(found, budget, "long.png"))
    rows = [line for line in section.splitlines() if line.startswith("| dp |")]
    assert rows == ["| dp | `maven+recipe` | 10 | 0 | 5.00 (10) | 3.00 | 6.00 | 1.50 / 1.50 |",
                    "| dp | `mgn+recipe` | 10 | 0 | 4.00 (10) | 2.00 | 4.00 |  |",
                    "| dp | `maven+recipe` | 40 | 0 | 2.00 (20) | 1.50 | 3.00 | 0.75 / 0.50 |",
                    "| dp | `mgn+recipe` | 40 | 0 | 3.00 (30) | 2.00 | 6.00 |  |"]
    assert "![validation rollout error vs training steps, beyond the budget](long.png)" in section
    assert study.plot_long_curves(found, budget, tmp_path / "long.png").stat().st_size > 0
    assert study.long_section([], budget, None) == []


def test_a_variant_is_a_row_of_its_own_after_its_base_row(tmp_path):
    """`--variant NAME --overrides ...` runs: a row `model[+fit]+NAME` after the row without
    the variant, compared with the fit rows when it has the fit, its overrides listed."""
    def rec(model, seed, per, variant=""):
        return dict(_record(model, seed, 50.0, float(np.mean(per))), scripted_fit=True,
                    per_trajectory_pos_all=per, variant=variant,
                    overrides=["model.processor_mlp_layers=2"] if variant else [])
    records = [rec("mgn", 0, [100.0, 100.0]), rec("maven", 0, [50.0, 400.0], "pmlp2"),
               rec("maven", 0, [200.0, 200.0])]
    assert study.run_name("mbd", "maven", "small", 1000, 0, True, "pmlp2") == \
        "mbd-maven+fit+pmlp2-small-1000-s0"
    assert list(study.by_model(records)) == ["maven+fit", "maven+fit+pmlp2", "mgn+fit"]
    study.write_report(records, tmp_path, STUDIES)
    page = (tmp_path / "study.md").read_text()
    with_fit = page[page.index("maven+fit against each model with the fit"):]
    assert "- maven+fit+pmlp2: lower in 1 of 2 pairs, ratio 1.41" in with_fit  # √(200/50 · 200/400)
    assert "- mgn+fit: lower in 0 of 2 pairs, ratio 2.00" in with_fit
    variant = page[page.index("maven+fit+pmlp2 against each model with the fit"):]
    assert "- maven+fit: lower in 1 of 2 pairs, ratio 0.71" in variant  # the same pairs, inverted
    assert "- mgn+fit: lower in 1 of 2 pairs, ratio 1.41" in variant  # √(50/100 · 400/100)
    mgn = page[page.index("mgn+fit against each model with the fit"):]  # every fit row compares
    assert "- maven+fit+pmlp2: lower in 1 of 2 pairs, ratio 0.71" in mgn
    assert "- `+pmlp2`: `model.processor_mlp_layers=2`" in page
    saved = json.loads((tmp_path / "study.json").read_text())
    assert [r["variant"] for r in saved["runs"]] == ["", "pmlp2", ""]  # as given
    cmd = study.train_command("mbd", "maven", "small", 10, 0, tmp_path, tmp_path, False, True,
                              ["model.processor_mlp_layers=2"])
    assert "--config.model.processor_mlp_layers=2" in cmd


def test_a_variant_name_keeps_its_overrides(tmp_path):
    """A finished variant's result is reused only for the overrides it was trained with: the
    same name with other overrides is refused instead of skipped."""
    name = study.run_name("mbd", "maven", "small", 10, 0, True, "wide")
    (tmp_path / f"{name}.json").write_text(json.dumps({"overrides": ["model.latent=35"]}))
    args = ("mbd", "maven", "small", 10, 0, tmp_path, tmp_path / "runs", tmp_path, True, "wide")
    assert study.run_one(*args, ["model.latent=35"]) == tmp_path / f"{name}.json"
    with pytest.raises(SystemExit, match="was trained with overrides model.latent=35, not "
                                         "model.latent=40; give the new overrides a new"):
        study.run_one(*args, ["model.latent=40"])
    assert not (tmp_path / "runs").exists()  # nothing was trained


def test_a_family_keeps_every_command_that_trained_at_its_budget():
    """Each invocation that trained adds its command once; `--report-only` adds none; a new
    budget (preset or steps) starts the list again."""
    base = {"commands": ["study A"], "preset": "small", "steps": 400}
    assert study.study_commands(base, "study B", "small", 400) == ["study A", "study B"]
    assert study.study_commands(base, "study A", "small", 400) == ["study A"]
    assert study.study_commands(base, None, "small", 400) == ["study A"]
    assert study.study_commands(base, "study B", "small", 1000) == ["study B"]
    assert study.study_commands({}, None, "small", 400) == []


def test_a_study_file_with_one_command_per_family_reads_as_a_list(tmp_path):
    old = {"runs": [], "studies": {"mbd": {"command": "study A", "preset": "small", "steps": 10}}}
    (tmp_path / "study.json").write_text(json.dumps(old))
    assert study.recorded_studies(tmp_path) == {
        "mbd": {"commands": ["study A"], "preset": "small", "steps": 10}}


def test_study_refuses_a_variant_without_overrides_and_an_unknown_override(capsys):
    for argv, message in [(["--variant", "x"], "--variant NAME and --overrides"),
                          (["--variant", "fit", "--overrides", "model.layers=2"], "not 'fit'"),
                          (["--variant", "x", "--overrides", "model.nope=2"],
                           "unknown key 'model.nope'")]:
        with pytest.raises(SystemExit):
            study.main(argv + ["--report-only"])
        err = capsys.readouterr().err.strip().splitlines()
        assert message in err[-1] and "Traceback" not in err[-1]


def test_checkpoint_is_chosen_by_validation_rollout_and_minutes_stop_training(reference,
                                                                             tmp_path):
    log = layout.read_log(reference["run"] / layout.LOG_NAME)
    valid = {e["step"]: e["valid_score"] for e in log if "valid_score" in e}
    assert sorted(valid) == [10, 20, 30] and all(math.isfinite(v) for v in valid.values())
    for e in (e for e in log if "valid_score" in e):  # the worse horizon against the better
        ref = {h: min(e[f"valid_rollout{h}_{p}"] for p in ("baseline", "scripted_fit"))  # predictor
               for h in ("", "_50")}
        assert e["valid_score"] == pytest.approx(max(e["valid_rollout"] / ref[""],
                                                     e["valid_rollout_50"] / ref["_50"]))
    config = json.loads((reference["run"] / layout.CONFIG_NAME).read_text())
    with Checkpointer(reference["run"] / "checkpoints", config) as ck:
        assert ck.best_step() == min(valid, key=valid.get)
    metrics = json.loads((reference["run"] / "metrics.json").read_text())
    assert metrics["checkpoint_step"] == min(valid, key=valid.get)

    run = tmp_path / "budget"
    proc = run_train(["--run", str(run), "--data", str(reference["data"]), "--no-eval",
                 "--minutes", "0.0001"], reference["cache"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "stopped at step 1: the 0.0001-minute training budget is spent" in proc.stdout
    budget_log = layout.read_log(run / layout.LOG_NAME)
    assert [e["step"] for e in budget_log] == [1, 1]  # a train line and a validation line
    assert (run / "checkpoints" / "1").is_dir()


def test_eval_on_another_dataset_writes_its_own_metrics(reference, tmp_path):
    other = tmp_path / "fresh"  # same family, another seed: scenes the run never saw
    generate("mbd", str(other), 0, 0, 2, seed=7, workers=1, preset="tiny")
    run = tmp_path / "run"
    subprocess.run(["cp", "-r", str(reference["run"]), str(run)], check=True)
    own = (run / "metrics.json").read_bytes()
    cmd = [sys.executable, "-m", "experiments.evaluate", "--run", str(run), "--quiet"]
    proc = subprocess.run(cmd + ["--data", str(other)], cwd=ROOT, env=train_env(reference["cache"]),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (run / "metrics.json").read_bytes() == own
    m = json.loads((run / "metrics-fresh.json").read_text())
    assert m["data"] == str(other.absolute()) and m["num_trajectories"] == 2
    for key in ("rmse_50", "rmse_all", "rmse_50_std", "baseline_rmse_50", "baseline_rmse_all"):
        assert all(math.isfinite(v) for v in m[key].values()), key
    assert len(m["per_trajectory"]) == 2
    per = [t["pos"] for t in m["per_trajectory"]]
    assert m["rmse_all_std"]["pos"] == pytest.approx(np.std(per), rel=1e-6)

    dp = tmp_path / "dp"
    generate("dp", str(dp), 0, 0, 1, seed=0, workers=1, preset="tiny")
    proc = subprocess.run(cmd + ["--data", str(dp)], cwd=ROOT, env=train_env(reference["cache"]),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert lines == [f"error: {dp}: dp data ('dp-tiny'), the run was trained on mbd data"]


def test_study_trains_each_run_once_and_writes_the_pages(reference, tmp_path):
    """Two seeds of a variant (named config overrides): each trained once with the overrides,
    its rows and pages written; run again, nothing trains."""
    docs, runs = tmp_path / "docs", tmp_path / "runs"
    cmd = [sys.executable, "-m", "experiments.research.study", "--models", "maven",
           "--seeds", "0,1", "--preset", "tiny", "--steps", "3", "--data", str(reference["data"]),
           "--runs", str(runs), "--docs", str(docs), "--variant", "pmlp2", "--overrides",
           "model.processor_mlp_layers=2"]
    env = train_env(reference["cache"])
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("$ python -m experiments.train") == 2
    assert proc.stdout.count("--config.model.processor_mlp_layers=2") == 2
    results = sorted(p.name for p in (docs / "study").iterdir())
    # mbd's default inputs carry the scripted fit (configs.SCRIPTED_FIT): the rows say so
    assert results == ["mbd-maven+fit+pmlp2-tiny-3-s0.json", "mbd-maven+fit+pmlp2-tiny-3-s1.json"]
    assert proc.stdout.count("--config.model.scripted_fit=True") == 2
    saved = json.loads((docs / "study.json").read_text())
    assert [(r["model"], r["seed"], r["train_steps"], r["scripted_fit"], r["variant"])
            for r in saved["runs"]] == [("maven", s, 3, True, "pmlp2") for s in (0, 1)]
    assert "| maven+fit+pmlp2 | 2 | 16 x 2 |" in (docs / "study.md").read_text()
    # each run's file records the code it was trained with (docs_check's provenance)
    run = json.loads((docs / "study" / results[0]).read_text())["provenance"]
    assert run["code"]["sha256"] == provenance.code_hash(study.CODE) and run["commit"]
    # one more hidden layer (16 x 16 weights + 16 biases) in each processor MLP of each layer
    # than the reference run (the same tiny MAVEN on mbd without the overrides)
    plain = json.loads((reference["run"] / "metrics.json").read_text())["num_params"]
    extra = saved["runs"][0]["num_params"] - plain
    assert extra > 0 and extra % (16 * 16 + 16) == 0
    again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "$ python" not in again.stdout  # finished runs are skipped
