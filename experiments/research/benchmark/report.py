"""docs/benchmarks.md from a run's result: the matmul probe, one row per (model, scene), each
family's defaults' speed against their rollout error (from docs/study.json), where a step goes,
the targets, the paper's reference times, how the figures are measured; and the writer of both
outputs. The paper's Table 5 is the only data here (`PAPER_MS`); everything
else comes from the measured result."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from experiments import input_pipeline as ip

# The source files a benchmark times: its JSON records their hash (`provenance`), and
# `experiments.research.docs_check` reports the JSON as stale once they change.
CODE = ("maven_jax/**/*.py", "!maven_jax/io.py")  # io.py: mesh files and results, untimed

# Paper Table 5 (tab:time): inference ms/step on one RTX 3090, per model and dataset family.
PAPER_GPU = "RTX 3090"
PAPER_MS = {"maven": {"cg": 25.48, "dp": 48.27, "mbd": 23.57},
            "mgn": {"cg": 18.37, "dp": 39.73, "mbd": 17.42},
            "fignet": {"cg": 24.15, "dp": 43.08, "mbd": 17.08},
            "gt": {"cg": 22.02, "dp": 54.83, "mbd": 22.34},
            "hcmt": {"cg": 55.05, "dp": 64.94, "mbd": 43.68},
            "hood": {"cg": 51.37, "dp": 57.28, "mbd": 36.45}}

# The study rows (docs/study.json, named as `study.label` names them) whose rollout error goes
# next to each family's speed: per family and benchmark variant, the first name listed that
# docs/study.json has runs of. dp and cg list their `recipe` re-runs first (the default recipe
# re-run), then the 3-seed rows of the default recipe (MAVEN: `study.DEFAULT_ROWS`) and MGN's
# of the same variant; mbd: the default row and MGN's correction to the scripted fit (the
# README's results table).
ERROR_ROWS = {
    "mbd": {"maven@32x3": ("maven+fit+noconst", "maven+fit+base", "maven+fit+corrpf2"),
            "mgn@42x3": ("mgn+fit+noconst", "mgn+fit+base", "mgn+fit+corrn01")},
    "dp": {"maven@32x3": ("maven+recipe", "maven+noise01mm"),
           "mgn@42x3": ("mgn+recipe", "mgn+noise01mm")},
    "cg": {"maven@32x3": ("maven+recipe", "maven+noise005mm"),
           "mgn@42x3": ("mgn+recipe", "mgn+noise005mm")},
}
STUDY_JSON = "study.json"  # beside the page: where `write_outputs` reads the study from

METHOD = (
    "ms/step: the jitted `lax.scan` rollout after compile, median of repeats with "
    "`block_until_ready`; compile s: its lower + compile; peak MB: XLA's buffer assignment of "
    "that executable (arguments + outputs + temporaries - aliased).",
    "GFLOP/step: XLA's cost analysis of the step compiled with its layers unrolled (XLA counts "
    "a while-loop body, a scanned layer stack, once; tests/test_benchmark.py checks the count "
    "against F(1) + (L-1)(F(2) - F(1)) from 1 and 2 layers).",
    "GFLOP/s: GFLOP/step / (ms/step). % of matmul: against the square `a @ w` probe timed "
    "right before each timed rollout (one probe per rollout), the median of the per-pair ratios, "
    "so a machine that slows down between figures does not move the share; `matmul_gflops` of a "
    "record is the median of its own probes.",
    "Where a step goes: the model's geometry (element geometry, or mesh-edge geometry for node "
    "models), its contact search and its network (encoders, L message-passing layers, decoder), "
    "each jitted alone on the first step's inputs.",
    "train steps/s: the training pipeline's jitted step (value_and_grad of the vmapped loss over "
    "the run's `train_batch` windows, `train_microbatch` at a time, Adam, state donated), median "
    "after one warm-up step.",
    "Contact pair slots: sized from the scene's own frames as training sizes them from the "
    f"training split (`input_pipeline.fit_capacity`: {ip.CAPACITY_MARGIN} x the most pairs, "
    "bucketed); the bucket column `contacts` of the JSON records them.",
    "FEM s/step: `data_tools.bench_generate.seconds_per_load_step` on the generator's own scene "
    "of the family (compile excluded), in the same run, averaged over the whole trajectory by "
    "default (`--fem-steps N`: its first N load steps, which come before most contact and "
    "plasticity and are cheaper); speed-up = FEM s/step / model s/step.",
)


def _f(v, spec: str = ".2f") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def _ms_share(ms: float, share: float) -> str:
    return f"{_f(ms, '.1f')} ({_f(100 * share, '.0f')}%)"


def _verdict(value: float | None, target: float, at_most: bool = False) -> str:
    if value is None:
        return "n/a"
    return "met" if (value <= target if at_most else value >= target) else "not met"


def gpu_lines(result: dict) -> list[str]:
    """Where the run's device stands against the GPU target (from the run's own targets)."""
    t = result["targets"]
    paper = (f"the paper's MAVEN takes {PAPER_MS['maven']['mbd']} ms/step on MBD on an "
             f"{PAPER_GPU}")
    if result["backend"] == "cpu":
        aim = (f"; the target there is <= {_f(t['maven_mbd_gpu_ms_target'], 'g')} ms/step"
               if t else "")
        return ["**GPU:** this run is on the CPU. `experiments/research/bench_gpu.sh` runs the "
                "same",
                "benchmark on a GPU machine in one short call and writes",
                f"`docs/benchmarks_gpu.{{json,md}}`; {paper}{aim}."]
    lines = [f"**GPU:** measured on {result['device']} (`experiments/research/bench_gpu.sh`); "
             f"{paper}."]
    if t:
        ms, aim = t["maven_mbd_ms_per_step"], t["maven_mbd_gpu_ms_target"]
        lines.append(f"MAVEN on mbd: {_f(ms)} ms/step (target <= {_f(aim, 'g')}: "
                     f"{_verdict(ms, aim, at_most=True)}).")
    return lines


def target_lines(t: dict) -> list[str]:
    """The Markdown bullets of `records.targets(...)`: both targets, met or not, and the
    speed-up target's step budget against the model's FLOP floor on this machine."""
    if not t:
        return ["- MAVEN on mbd was not part of this run."]
    frac, speed = t["maven_mbd_matmul_fraction"], t["maven_mbd_speedup_vs_fem"]
    frac_aim, speed_aim = t["maven_mbd_matmul_fraction_target"], t["maven_mbd_speedup_target"]
    lines = [
        f"- Share of the measured matmul throughput: {_f(100 * frac, '.0f')}% "
        f"(target >= {_f(100 * frac_aim, '.0f')}%: {_verdict(frac, frac_aim)}).",
        f"- Speed-up over the ground-truth solver per step: {_f(speed, '.1f')}x "
        f"(target >= {_f(speed_aim, 'g')}x: {_verdict(speed, speed_aim)}).",
    ]
    if t.get("maven_mbd_budget_ms") is not None:
        budget, floor = t["maven_mbd_budget_ms"], t["maven_mbd_flop_floor_ms"]
        verdict = (f"so no implementation reaches {_f(speed_aim, 'g')}x at this model size on "
                   "this machine" if floor > budget else
                   f"so {_f(speed_aim, 'g')}x is possible in principle here")
        lines.append(f"- {_f(speed_aim, 'g')}x needs <= {_f(budget)} ms/step. MAVEN's "
                     f"{_f(t['maven_mbd_gflops_per_step'], '.2f')} GFLOP/step take at least "
                     f"{_f(floor)} ms even at 100 % of the measured matmul limit, {verdict}.")
    smaller = {v: x for v, x in t.get("maven_mbd_speedups", {}).items() if v != "maven"}
    if smaller:
        lines.append("- Smaller MAVEN on the same scene: " + "; ".join(
            f"{v} {_f(x, '.1f')}x ({_verdict(x, speed_aim)})"
            for v, x in smaller.items()) + " (their rollout error: `docs/pareto.md`).")
    return lines


def load_study(path: Path) -> dict | None:
    """docs/study.json, or None where there is none."""
    return json.loads(path.read_text()) if path.is_file() else None


def study_row(study: dict, family: str, variant: str) -> tuple[str | None, list[dict]]:
    """(the name of `ERROR_ROWS`'s first row of the family's variant with runs in the study,
    its runs); (None, []) when none has any."""
    from experiments.research.study import label

    runs = {}
    for r in study.get("runs", []):
        if r["dataset"] == family:
            runs.setdefault(label(r["model"], r.get("scripted_fit", False),
                                  r.get("variant", "")), []).append(r)
    name = next((n for n in ERROR_ROWS.get(family, {}).get(variant, ()) if n in runs), None)
    return name, runs.get(name, [])


def _sig(values) -> str:
    """'mean ± std' over seeds at about 3 significant digits of the mean (bare for one seed),
    as docs/study.md writes them."""
    m = float(np.mean(values))
    s = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    spec = ",.0f" if abs(m) >= 100 else ".1f" if abs(m) >= 10 else ".2f" if abs(m) >= 1 else ".3f"
    return f"{m:{spec}} ± {s:{spec}}" if len(values) > 1 else f"{m:{spec}}"


def _dropped(runs: list[dict]) -> str:
    steps = [r.get("contact_overflow_steps") for r in runs]
    if any(n for n in steps if n):
        bad = [n for n in steps if n]
        return f"{sum(bad)} steps in {len(bad)} of {len(runs)} runs: not a result"
    return "not recorded" if any(n is None for n in steps) else "none"


def speed_error_lines(result: dict, study: dict | None) -> list[str]:
    """Per family the default MAVEN and MGN 42 x 3: this run's ms/step and speed-up over the
    solver, next to their study row's rollout error and constant velocity's (`ERROR_ROWS`)."""
    commit = ((study or {}).get("provenance") or {}).get("commit")
    lines = ["## Speed against error (each family's defaults)", "",
             "Per family the default MAVEN (32 x 3, the `small` preset) and MGN 42 x 3: this "
             "run's ms/step and speed-up over the ground-truth solver (FEM s/load step / model "
             "s/step) next to the test-split position RMSE x10³ (mbd mm, dp and cg m) of the "
             "study row trained with that configuration, mean ± std over its seeds, and "
             "constant velocity's on the same test frames. The study's rows come from "
             "`docs/study.json`" + (f" (commit `{commit[:7]}`)" if commit else "")
             + ", by `report.ERROR_ROWS`: per family and model the first row listed there that "
             "the study has (dp and cg: the `recipe` re-runs where they exist, else the 3-seed "
             "rows of the default recipe).", ""]
    if study is None:
        return lines + ["No `docs/study.json` beside this page: no errors to show."]
    lines += ["| family | model | ms/step | FEM s/step | speed-up vs FEM | study row | seeds "
              "| pos 50 steps | pos whole | constant velocity 50 / whole | study: dropped pairs "
              "|", "| --- | --- | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | --- |"]
    families = [f for f in ERROR_ROWS if f in result["fem"]
                or any(r["scene"] == f for r in result["records"])]
    for family in families:
        fem = result["fem"].get(family, {}).get("s_per_step")
        cv = study.get("constant_velocity", {}).get(family)
        cv_cell = (f"{_sig([cv['rmse_50']['pos']])} / {_sig([cv['rmse_all']['pos']])}"
                   if cv else "n/a")
        for variant in ERROR_ROWS[family]:
            rec = next((r for r in result["records"]
                        if r["variant"] == variant and r["scene"] == family), None)
            ms = rec["ms_per_step"] if rec else None
            speed = fem / (ms / 1e3) if fem is not None and ms else None
            if rec and rec.get("contact_overflow_steps"):
                speed_note = f" (dropped pairs in {rec['contact_overflow_steps']} steps)"
            else:
                speed_note = ""
            name, runs = study_row(study, family, variant)
            err = ([_sig([r[k]["pos"] for r in runs]) for k in ("rmse_50", "rmse_all")]
                   if runs else ["n/a", "n/a"])
            row = f"`{name}`" if name else ("none of " + ", ".join(
                f"`{n}`" for n in ERROR_ROWS[family][variant]))
            lines.append(f"| {family} | {variant}{speed_note} | {_f(ms)} | {_f(fem, '.3f')} "
                         f"| {_f(speed, '.1f')} | {row} | {len(runs)} | {err[0]} | {err[1]} "
                         f"| {cv_cell} | {_dropped(runs) if runs else 'n/a'} |")
    return lines + ["", "n/a in the speed columns: the variant was not part of this run "
                    "(`make bench` times both on every family; `--quick` too)."]


def markdown(result: dict, study: dict | None = None) -> str:
    """docs/benchmarks.md: how it was made, the matmul probe, one row per (model, scene), the
    defaults' speed against their error (`study`: docs/study.json, None for none)."""
    mm = result["matmul_gflops"]
    commit = (result.get("provenance") or {}).get("commit")
    at = f" at commit `{commit[:7]}`" if commit else ""
    lines = [
        "# Benchmarks: speed, FLOPs, memory, training rate, ground-truth solver",
        "",
        f"Generated by `{result['command']}`{at} on **{result['device']}** (jax "
        f"{result['jax_version']}, backend `{result['backend']}`), {result['created']}.",
        "Regenerate with `make bench` (full) or `make bench QUICK=1`; the raw figures are in",
        "`benchmarks.json` (one record per model and scene). Times are medians of repeats after",
        "compile; nothing here is asserted by a test. How the solver's and the models' cost",
        "grow with the mesh: [benchmarks_scaling.md](benchmarks_scaling.md) (`make "
        "bench-scaling`).",
        "",
        *gpu_lines(result),
        "",
        "## Dense matmul throughput (same run, plain `a @ w` under jit)",
        "",
        "| probe (m x k x n) | GFLOP/s |",
        "| --- | ---: |",
        *[f"| {k} | {v:.1f} |" for k, v in mm.items()],
        "",
        f"The `% of matmul` below compares each model with `{result['matmul_limit_probe']}` "
        "(the machine's compute limit) timed right before each of its rollouts (`probe "
        "GFLOP/s`: their median), because this throughput drifts during a run.",
        "",
        "## Per model and scene",
        "",
        "| model | scene | latent x layers | params | ms/step | compile s | peak MB | GFLOP/step "
        f"| GFLOP/s | probe GFLOP/s | % of matmul | train steps/s (batch "
        f"{result['options']['train_batch']}) | FEM s/step "
        "| speed-up vs FEM |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: |",
    ]
    for r in result["records"]:
        lines.append(
            f"| {r['variant']} | {r['scene']} | {r['latent']} x {r['layers']} "
            f"| {r['num_params']:,} | {_f(r['ms_per_step'])} "
            f"| {_f(r['compile_s'], '.1f')} | {_f(r['peak_mem_mb'], '.1f')} "
            f"| {_f(r['gflops_per_step'], '.3f')} | {_f(r['achieved_gflops'], '.1f')} "
            f"| {_f(r['matmul_gflops'], '.1f')} "
            f"| {_f(100 * r['matmul_fraction'], '.0f')} | {_f(r['train_steps_per_s'], '.3f')} "
            f"| {_f(r['fem_s_per_step'], '.3f')} | {_f(r['speedup_vs_fem'], '.1f')} |")
    lines += [
        "",
        *speed_error_lines(result, study),
        "",
        "## Where a step goes (ms, share of ms/step)",
        "",
        "Geometry, contact search and the network (message passing: encoders, the L processor",
        "layers, decoder) are timed as separate jitted functions on the first step's inputs.",
        "`other` (feature assembly, normalisation, integration) is what remains of ms/step;",
        "shares are approximate (separately compiled pieces fuse differently).",
        "",
        "| model | scene | geometry | contact search | network (message passing) | other "
        "| contacts (step 1) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in result["records"]:
        sp, sh = r["split_ms"], r["split_share"]
        other = r["ms_per_step"] - sum(v for v in sp.values() if np.isfinite(v))
        cells = [_ms_share(sp[k], sh[k]) for k in ("geometry", "contact", "message_passing")]
        lines.append(f"| {r['variant']} | {r['scene']} | {' | '.join(cells)} "
                     f"| {_ms_share(other, other / r['ms_per_step'])} "
                     f"| {r['num_contacts_first_step']} |")
    lines += ["", "## Targets (issue 7, MAVEN on the MBD-size scene)", "",
              *target_lines(result["targets"])]
    lines += ["", f"## Paper reference (ms/step, {PAPER_GPU}, Table 5 'inference time')", "",
              "| model | cg | dp | mbd |", "| --- | ---: | ---: | ---: |",
              *[f"| {m} | {v['cg']} | {v['dp']} | {v['mbd']} |" for m, v in PAPER_MS.items()],
              "", "## Scenes and ground-truth solver", ""]
    for name, fem in result["fem"].items():
        desc = next((r["scene_description"] for r in result["records"] if r["scene"] == name), "")
        lines.append(f"- `{name}`: {desc}; FEM: {_f(fem['s_per_step'], '.3f')} s/step "
                     f"({fem['note']}).")
    lines += ["", "Scenes are `maven_jax.meshgen` boxes at the sizes of the paper's datasets "
              "(`experiments/research/benchmark/scenes.py`, `SCENES`); the FEM figure is the "
              "generator's own scene of the same family. Numerical stability "
              "(tests/test_stability.py): `docs/stability.md`.", "",
              "## How the figures are measured", "",
              *[f"- {m}" for m in METHOD]]
    return "\n".join(lines) + "\n"


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return x.item()
    return x


def write_outputs(result: dict, out_json: Path | None, out_md: Path,
                  study_json: Path | None = None) -> None:
    """Write the JSON (NaN as null; not when `out_json` is None) and the Markdown page, its
    errors from `study_json` (default: `STUDY_JSON` beside the page)."""
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(_jsonable(result), indent=2) + "\n")
    out_md.write_text(markdown(result, load_study(study_json or out_md.with_name(STUDY_JSON))))
