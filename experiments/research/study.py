"""The seeded study (paper Tables 1-2 at CPU scale): every model x seeds at one budget.

    python -m experiments.research.study [--dataset mbd] [--models maven,mgn,...] [--seeds 0,1,2]
                                         [--steps N] [--scripted-fit on|off] [--data data/mbd]
                                         [--runs runs/study]
                                         [--variant NAME --overrides KEY=VALUE ...]

Each (model, seed) trains with `experiments.train` at the `small` preset (same data, steps,
batch, schedule, inputs; only the architecture and the seed differ) and is evaluated on the
test split. Its result goes to
`docs/study/<dataset>-<model>[+fit][+variant]-<preset>-<steps>-s<seed>.json` when it finishes
(`+fit`: vertex inputs with the scripted fit, `model.scripted_fit`; `+variant`: a named set of
config overrides, e.g. `--variant pmlp2 --overrides model.processor_mlp_layers=2`, which puts a
hypothesis about a model to the same seeds and budget as its row), so the study grows across
invocations even when run folders are lost: a run whose result file exists is skipped, an
interrupted one resumes from its checkpoints. `docs/study.json` (docs/metrics.md) and
`docs/study.md` are rebuilt every time from the result files of every family's study budget
(the one given now for `--dataset`, the one `docs/study.json` records for the others): the
families side by side in the paper's Table 1 layout next to the paper's numbers, then per
family mean ± std over seeds, the model-free rows, paired comparisons and learning curves.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import metrics  # noqa: E402
from experiments.configs import (  # noqa: E402
    DEFAULTS,
    apply_overrides,
    check_name,
    get_config,
    known,
)
from experiments.layout import (  # noqa: E402
    CONFIG_NAME,
    LOG_NAME,
    METRICS_NAME,
    default_data_dir,
    read_log,
)
from experiments.research import provenance  # noqa: E402

# The source files the study's rows describe: docs/study.json and each run's result file record
# their hash (`provenance`); `experiments.research.docs_check` reports study.json as stale once
# they change.
CODE = ("maven_jax/models/*.py", "maven_jax/features.py", "maven_jax/simulator.py")
# The study row that measured each family's default configuration (`make train DATASET=...`:
# DEFAULTS["model"] at the `small` preset, `experiments.configs`): its variant pins the settings
# that became the default (docs/training.md).
DEFAULT_ROWS = {"mbd": "maven+fit+base", "dp": "maven+recipe", "cg": "maven+recipe"}
# Per family the variant under which MAVEN and MGN were trained at one recipe (target, noise,
# pushforward, steps, microbatch, checkpoint rule; parameters within 10 %): the page's
# "MAVEN against MGN" rows are `maven<suffix>` and `mgn<suffix>`.
RECIPE_ROWS = {"mbd": "+fit+base", "dp": "+recipe", "cg": "+recipe"}

CURVE_MODELS = ("maven", "maven+fit", "mgn", "mgn+fit")  # rows drawn in the learning-curve plot
# Paper Table 1: rollout RMSE x10³ on the paper's own datasets, its columns (family, field) in
# its order; per model {horizon: [(mean, std) per column]}.
TABLE1_COLUMNS = (("cg", "pos"), ("dp", "pos"), ("dp", "stress"), ("mbd", "pos"),
                  ("mbd", "stress"), ("mbd", "peeq"))
PAPER_TABLE1 = {
    "mgn": {"rmse_50": [(6.38, 0.39), (14.01, 0.087), (24_495_364, 793_284), (686.19, 70.51),
                        (12_508.07, 392.56), (0.24, 0.045)],
            "rmse_all": [(16.89, 0.49), (23.65, 0.19), (30_623_890, 457_279), (2_012.16, 299.60),
                         (9_737.58, 287.61), (1.45, 0.060)]},
    "gt": {"rmse_50": [(6.15, 0.37), (14.72, 0.30), (24_384_076, 915_030), (678.87, 39.99),
                       (10_368.29, 1_737.58), (0.41, 0.060)],
           "rmse_all": [(16.69, 0.62), (26.77, 0.52), (32_171_330, 224_721), (1_406.61, 72.84),
                        (14_255.72, 1_203.51), (2.07, 0.083)]},
    "hcmt": {"rmse_50": [(6.14, 0.29), (14.46, 0.47), (22_335_358, 663_289), (851.86, 52.23),
                         (17_940.56, 2_662.00), (0.45, 0.010)],
             "rmse_all": [(16.87, 0.24), (24.94, 0.76), (30_317_188, 457_279), (2_003.30, 77.71),
                          (11_539.27, 834.80), (1.30, 0.16)]},
    "hood": {"rmse_50": [(6.96, 0.083), (14.27, 0.32), (23_474_653, 259_738), (623.57, 23.47),
                         (11_739.02, 982.37), (0.37, 0.078)],
             "rmse_all": [(18.84, 0.85), (24.01, 0.30), (30_941_529, 683_294), (1_762.41, 35.92),
                          (8_352.52, 482.60), (1.56, 0.093)]},
    "fignet": {"rmse_50": [(6.26, 0.086), (14.74, 0.18), (23_926_010, 93_458), (515.17, 67.13),
                           (5_583.71, 1_060.30), (0.22, 0.12)],
               "rmse_all": [(17.59, 0.51), (26.51, 0.23), (31_491_198, 237_542),
                            (1_030.57, 15.90), (5_402.31, 805.40), (1.09, 0.52)]},
    "maven": {"rmse_50": [(5.21, 0.0056), (13.78, 0.17), (21_657_348, 170_228), (276.73, 44.46),
                          (4_901.56, 46.06), (0.20, 0.068)],
              "rmse_all": [(15.41, 0.11), (23.41, 0.32), (27_907_490, 158_020), (810.42, 24.08),
                           (4_776.72, 71.20), (1.01, 0.024)]},
}
# The model-free predictors of docs/study.json by the key prefix of their entries in a run's
# metrics.json (`experiments.rollouts.MODEL_FREE`)
MODEL_FREE_KEYS = {"constant_velocity": "baseline", "scripted_fit": "scripted_fit"}
FREE_LABELS = {"constant_velocity": "constant velocity", "scripted_fit": "scripted fit alone"}
FREE_ENTRIES = ("rmse_50", "rmse_all", "rmse_50_std", "rmse_all_std")  # spread over test scenes


def label(model: str, scripted_fit: bool, variant: str = "") -> str:
    """A study row's name: the model, `+fit` when its vertex inputs carry the scripted fit,
    `+variant` when the run has that variant's config overrides."""
    return model + ("+fit" if scripted_fit else "") + (f"+{variant}" if variant else "")


def run_name(dataset: str, model: str, preset: str, steps: int, seed: int,
             scripted_fit: bool, variant: str = "") -> str:
    return f"{dataset}-{label(model, scripted_fit, variant)}-{preset}-{steps}-s{seed}"


def train_command(dataset: str, model: str, preset: str, steps: int, seed: int, data: Path,
                  run: Path, resume: bool, scripted_fit: bool,
                  overrides: Sequence[str] = ()) -> list[str]:
    """The `experiments.train` command line of one study run."""
    return ["-m", "experiments.train", "--dataset", dataset, "--model", model, "--preset", preset,
            "--steps", str(steps), "--config.train.seed=" + str(seed),
            f"--config.model.scripted_fit={scripted_fit}",
            *[f"--config.{o}" for o in overrides], "--run", str(run),
            "--data", str(data), "--quiet", *(["--resume"] if resume else [])]


def learning_curve(log: Sequence[dict]) -> list[list[float]]:
    """[[training minutes, validation rollout pos RMSE x10³], ...] of a run's checkpoints."""
    return [[e["train_s"] / 60.0, e["valid_rollout"]] for e in log if "valid_rollout" in e]


def result_record(run: Path, seed: int, preset: str, command: str, variant: str = "",
                  overrides: Sequence[str] = ()) -> dict:
    """The study record of a finished run (docs/metrics.md `runs` entry, + spread, curve)."""
    m = json.loads((run / METRICS_NAME).read_text())
    config = json.loads((run / CONFIG_NAME).read_text())
    log = read_log(run / LOG_NAME)
    train = [e for e in log if "loss" in e]
    keys = ("rmse_50", "rmse_all", "rmse_50_std", "rmse_all_std",
            *[f"{name}_{k}" for name in MODEL_FREE_KEYS.values() for k in FREE_ENTRIES])
    return {
        "model": m["model"], "dataset": m["dataset"], "seed": seed, "preset": preset,
        "scripted_fit": config["model"].get("scripted_fit", False),
        "variant": variant, "overrides": list(overrides),
        "latent": config["model"]["latent"], "layers": config["model"]["layers"],
        "num_params": m["num_params"], "train_steps": train[-1]["step"],
        "train_minutes": train[-1]["train_s"] / 60.0, "ms_per_step": m["ms_per_step"],
        **{k: m[k] for k in keys if k in m}, "checkpoint_step": m["checkpoint_step"],
        "num_trajectories": m["num_trajectories"], "nonfinite_rollouts": m["nonfinite_rollouts"],
        "contact_capacity": config["data"]["contact_capacity"],
        **{k: m.get(k) for k in ("contact_overflow_steps", "contact_overflow_pairs")},
        "device": m["device"], "curve": learning_curve(log),
        "score_curve": [[e["step"], e["valid_score"]] for e in log if "valid_score" in e],
        "command": command,
        "per_trajectory_pos_all": [None if t is None else t["pos"] for t in m["per_trajectory"]],
        "provenance": provenance.record(CODE, command),
    }


def run_one(dataset: str, model: str, preset: str, steps: int, seed: int, data: Path,
            runs: Path, results: Path, scripted_fit: bool, variant: str = "",
            overrides: Sequence[str] = ()) -> Path:
    """Train + evaluate one (model, seed) unless its result file exists; return that file."""
    name = run_name(dataset, model, preset, steps, seed, scripted_fit, variant)
    out = results / f"{name}.json"
    if out.exists():
        done = json.loads(out.read_text()).get("overrides", [])
        if done != list(overrides):
            raise SystemExit(f"error: {out}: variant {variant!r} was trained with overrides "
                             f"{' '.join(done) or 'none'}, not {' '.join(overrides)}; "
                             "give the new overrides a new --variant name")
        return out
    run = runs / name
    resume = (run / "checkpoints").is_dir() and any((run / "checkpoints").iterdir())
    cmd = train_command(dataset, model, preset, steps, seed, data, run, resume, scripted_fit,
                        overrides)
    print(f"$ python {shlex.join(cmd)}", flush=True)
    subprocess.run([sys.executable, *cmd], check=True)
    record = result_record(run, seed, preset, "python " + shlex.join(cmd[:-1] if resume else cmd),
                           variant, overrides)
    results.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    tmp.replace(out)
    return out


def load_results(results: Path, dataset: str, preset: str, steps: int) -> list[dict]:
    """The result records of one budget (dataset, preset, steps)."""
    return [json.loads(p.read_text())
            for p in sorted(results.glob(f"{dataset}-*-{preset}-{steps}-s*.json"))]


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample std (ddof=1; 0 for a single value)."""
    a = np.asarray(values, np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def by_model(records: Sequence[dict]) -> dict[str, list[dict]]:
    """Records by row (`label`: model, whether its inputs carry the scripted fit, variant;
    result files from before those options have neither), in registry order, without the fit
    first, each row before its variants (by name)."""
    out: dict[str, list[dict]] = {}
    for r in records:
        out.setdefault(label(r["model"], r.get("scripted_fit", False), r.get("variant", "")),
                       []).append(r)
    variants = sorted({r.get("variant", "") for r in records})
    order = [label(m, f, v) for m in known("model") for f in (False, True) for v in variants]
    return {k: out[k] for k in order if k in out}


def model_free(records: Sequence[dict]) -> dict:
    """{dataset: {predictor: {"rmse_50", "rmse_all" (+ "_std")}}} for the model-free predictors of
    MODEL_FREE_KEYS, identical for every run of a dataset (same test frames); a predictor is
    taken from the first record that carries it (result files from before the scripted fit was
    reported have constant velocity only)."""
    out: dict = {}
    for r in records:
        for predictor, prefix in MODEL_FREE_KEYS.items():
            if f"{prefix}_rmse_50" in r:
                out.setdefault(r["dataset"], {}).setdefault(
                    predictor, {k: r[f"{prefix}_{k}"] for k in FREE_ENTRIES
                                if f"{prefix}_{k}" in r})
    return out


def best_of(predictors: dict, key: str, field: str) -> float:
    """The lowest error of the model-free `predictors` (one dataset of `model_free`)."""
    return min(p[key][field] for p in predictors.values())


def paired(a: Sequence[dict], b: Sequence[dict]) -> tuple[int, int, float] | None:
    """Whole-rollout position error of model a against model b, paired by (seed, test
    trajectory) over the seeds both have: (a lower, pairs, geometric mean of a / b); None
    without common pairs. Pairing removes the spread between scenes and seeds that both share."""
    seeds_b = {r["seed"]: r.get("per_trajectory_pos_all") for r in b}
    pairs = [(x, y) for r in a if seeds_b.get(r["seed"]) and r.get("per_trajectory_pos_all")
             for x, y in zip(r["per_trajectory_pos_all"], seeds_b[r["seed"]])
             if x is not None and y is not None]
    if not pairs:
        return None
    x, y = np.asarray(pairs, np.float64).T
    return int(np.sum(x < y)), len(pairs), float(np.exp(np.mean(np.log(x / y))))


def _pm(values: Sequence[float], spec: str = ",.1f") -> str:
    """'mean ± std' over seeds; the bare value for one seed (a spread of one is not 0)."""
    m, s = mean_std(values)
    return f"{m:{spec}} ± {s:{spec}}" if len(values) > 1 else f"{m:{spec}}"


def family_section(records: Sequence[dict], commands: Sequence[str]) -> list[str]:
    """The lines of one family's section: rows, model-free rows, ratios, paired comparisons,
    the commands."""
    groups = by_model(records)
    free = next(iter(model_free(records).values()))
    fields = [f for f in metrics.REPORTED if f in free["constant_velocity"]["rmse_all"]]
    first = records[0]
    steps, preset = first["train_steps"], first["preset"]
    lines = [
        f"## {first['dataset']}: {steps} training steps per run",
        "",
        f"- Budget, identical for every run: {steps} steps, batch 8, the `{preset}` preset's "
        "schedule; runs differ only in the model, the seed and, in rows marked `+fit`, the "
        "vertex inputs (the scripted fit, `model.scripted_fit`), in a variant's rows its config "
        "overrides (listed under Commands). Train minutes are wall-clock on "
        f"{first['device']} (validation rollouts excluded).",
        f"- Test split: {first['num_trajectories']} trajectories; errors x10³ (docs/metrics.md), "
        "mean ± std over seeds (sample std). Checkpoints chosen by the validation score "
        "(docs/metrics.md: the worse horizon's ratio to the better model-free predictor) in "
        "runs whose file has a `score_curve`, by the whole-rollout validation error in older "
        "ones.",
        "- Timings come from whatever else the machine was running at the time: compare "
        "ms/step with docs/benchmarks.md, not across rows.",
        "",
        "| model | seeds | latent x layers | params | ms/step | train min | " +
        " | ".join(f"{f} 50 | {f} ALL" for f in fields) + " |",
        "| --- " * (6 + 2 * len(fields)) + "|",
    ]
    for model, rs in groups.items():
        cells = []
        for f in fields:
            cells += [_pm([r["rmse_50"][f] for r in rs]), _pm([r["rmse_all"][f] for r in rs])]
        ms = _pm([r["ms_per_step"] for r in rs], ".1f")
        minutes = _pm([r["train_minutes"] for r in rs], ".1f")
        lines.append(f"| {model} | {len(rs)} | {rs[0]['latent']} x {rs[0]['layers']} | "
                     f"{rs[0]['num_params']:,} | {ms} | {minutes} | " + " | ".join(cells) + " |")
    def free_cell(p: dict, key: str, f: str) -> str:
        std = p.get(f"{key}_std", {}).get(f)
        return f"{p[key][f]:,.1f}" + ("" if std is None else f" (± {std:,.1f} over scenes)")

    for predictor, p in free.items():
        lines.append(f"| {FREE_LABELS[predictor]} | - | - | 0 | - | - | " + " | ".join(
            f"{free_cell(p, 'rmse_50', f)} | {free_cell(p, 'rmse_all', f)}" for f in fields)
            + " |")
    few = [m for m, rs in groups.items() if len(rs) < 3]
    if few:
        lines += ["", f"**Incomplete**: {', '.join(few)} have fewer than 3 seeds so far; a row "
                  "with one seed is an anecdote, not a result. `make study` continues."]
    names = " and ".join(FREE_LABELS[p] for p in free)
    lines += ["", f"Position error relative to the better model-free predictor ({names}) on each "
              "horizon (mean over seeds; < 1 on both: the model earns its keep):", ""]
    for model, rs in groups.items():
        r50, rall = (np.mean([r[k]["pos"] for r in rs]) / best_of(free, k, "pos")
                     for k in ("rmse_50", "rmse_all"))
        keep = "earns its keep" if max(r50, rall) < 1 else "does not earn its keep"
        lines.append(f"- {model}: 50 steps {r50:.2f}, whole rollout {rall:.2f} ({keep})")
    # maven and each variant without the fit against every row; each row with the fit (a few)
    # against the other rows with the fit
    references = [m for m, rs in groups.items() if m == CURVE_MODELS[0]
                  or rs[0].get("variant") or rs[0].get("scripted_fit", False)]
    for reference in references:
        fit = groups[reference][0].get("scripted_fit", False)
        compared = [(m, paired(groups[reference], rs)) for m, rs in groups.items()
                    if m != reference and (rs[0].get("scripted_fit", False) or not fit)]
        if not any(c for _, c in compared):
            continue
        lines += ["", f"{reference} against each {'model with the fit' if fit else 'model'} over "
                  "the whole rollout, paired by seed and test trajectory (the same scene, the same "
                  f"seed): how often {reference}'s position error is lower, and the geometric mean "
                  f"of the ratio {reference} / model (< 1: {reference} better):", ""]
        lines += [f"- {m}: lower in {k} of {n} pairs, ratio {g:.2f}" for m, c in compared if c
                  for k, n, g in [c]]
    lines += ["", f"Commands ({first['dataset']}):", "", "```sh", *commands, "```", "",
              "Each run's own command is in its `docs/study/<run>.json` (`command`)."]
    if len({r.get("scripted_fit", False) for r in records}) > 1:
        lines[-1] += (" Rows marked `+fit` come from `--scripted-fit on`, the others from "
                      "`--scripted-fit off`.")
    variants = {r["variant"]: r["overrides"] for r in records if r.get("variant")}
    if variants:
        lines += ["", "Variants (`--variant NAME --overrides ...`; everything else as in the row "
                  "without the variant):", ""]
        lines += [f"- `+{v}`: " + ", ".join(f"`{o}`" for o in o_) for v, o_ in variants.items()]
    return lines


CURVE_PLOT = "study_curve.png"


def _style(ax, title: str, xlabel: str) -> None:
    """A learning-curve panel's title, axes (validation rollout error, log scale) and legend."""
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("validation rollout pos RMSE (x10³)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _save(fig, out: Path) -> Path:
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def curve_panels(records: Sequence[dict]) -> dict[str, dict[str, list[dict]]]:
    """{family: {row: records}} of the CURVE_MODELS runs with a curve (label before the first
    `+variant` part): the panels of the learning-curve plot (none: no plot)."""
    panels: dict[str, dict] = {}
    for r in records:
        if label(r["model"], r.get("scripted_fit", False)) in CURVE_MODELS and r["curve"]:
            panels.setdefault(r["dataset"], {}).setdefault(
                label(r["model"], r.get("scripted_fit", False), r.get("variant", "")),
                []).append(r)
    return panels


def plot_curves(records: Sequence[dict], out: Path) -> Path | None:
    """Validation rollout error vs training minutes for the CURVE_MODELS runs, one panel per
    family."""
    panels = curve_panels(records)
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (dataset, groups) in zip(axes[0], panels.items()):
        for k, (model, rs) in enumerate(groups.items()):
            for j, r in enumerate(rs):
                minutes, err = zip(*r["curve"])
                ax.plot(minutes, err, "o-", ms=2, lw=1, color=f"C{k % 10}",
                        label=model if j == 0 else None, alpha=0.8)
        _style(ax, dataset, "training minutes")
    return _save(fig, out)


LONG_CURVE_PLOT = "study_long_curve.png"


def long_records(results: Path, studies: dict[str, dict]) -> list[dict]:
    """Per family the result records of its recipe rows (RECIPE_ROWS) trained for more steps
    than its study budget: the runs of the longer learning curves (issue: one seed is enough
    for a curve)."""
    out = []
    for dataset, st in studies.items():
        for path in sorted(results.glob(f"{dataset}-*-{st['preset']}-*-s*.json")):
            r = json.loads(path.read_text())
            if (r["train_steps"] > st["steps"] and RECIPE_ROWS.get(dataset) ==
                    label("", r.get("scripted_fit", False), r.get("variant", ""))):
                out.append(r)
    return out


def step_curve(r: dict) -> list[tuple[int, float]]:
    """[(step, validation whole-rollout pos RMSE x10³)] of a run's checkpoints (its `curve` and
    `score_curve` come from the same log entries, in order)."""
    return [(step, err) for (step, _), (_, err) in zip(r["score_curve"], r["curve"])]


def curve_partners(long: Sequence[dict], records: Sequence[dict]) -> list[dict]:
    """The study-budget runs of the long runs' rows and seeds, to draw beside them."""
    keys = {(r["dataset"], r["model"], r.get("variant", ""), r["seed"]) for r in long}
    return [r for r in records
            if (r["dataset"], r["model"], r.get("variant", ""), r["seed"]) in keys]


def plot_long_curves(long: Sequence[dict], records: Sequence[dict], out: Path) -> Path | None:
    """Validation rollout error against training steps, one panel per family: each long run
    (solid) and the same row and seed at the study budget (dashed)."""
    families = sorted({r["dataset"] for r in long}, key=list(RECIPE_ROWS).index)
    if not families:
        return None
    fig, axes = plt.subplots(1, len(families), figsize=(6 * len(families), 4), squeeze=False)
    for ax, dataset in zip(axes[0], families):
        runs = [r for r in (*long, *curve_partners(long, records)) if r["dataset"] == dataset]
        for r in sorted(runs, key=lambda r: (r["model"], -r["train_steps"])):
            steps, err = zip(*step_curve(r))
            color = f"C{sorted({x['model'] for x in runs}).index(r['model'])}"
            is_long = r["train_steps"] > min(x["train_steps"] for x in runs)
            ax.plot(steps, err, "o-" if is_long else "s--", ms=3, lw=1, color=color,
                    label=f"{r['model']}, {r['train_steps']} steps, seed {r['seed']}")
            best = min(step_curve(r), key=lambda e: e[1])
            ax.plot(*best, "*", ms=10, color=color)
        _style(ax, f"{dataset}, rows {RECIPE_ROWS[dataset]} (star: the lowest)", "training step")
    return _save(fig, out)


def long_section(long: Sequence[dict], records: Sequence[dict], plot: str | None) -> list[str]:
    """The longer learning curves: per family and run its budget, its lowest validation error
    and where, its test errors, and MAVEN / MGN at each budget."""
    if not long:
        return []
    lines = ["## Learning curves beyond the budget", "",
             "One seed per row (a curve, not a result): each family's recipe rows trained for "
             "a multiple of the study budget, beside the same row and seed at the budget. The "
             "learning rate decays over each run's own steps, so a long run's early checkpoints "
             "are not the budget run's; a run resumed to a new total decays from its rate where "
             "it stopped (docs/training.md, \"Training longer\"). Validation: whole rollouts "
             "of the validation split; test: the checkpoint with the lowest validation score, "
             "position RMSE x10³.", "",
             "| family | row | steps | seed | lowest validation error (step) | test pos 50 | "
             "test pos ALL | MAVEN / MGN, 50 / ALL |", "| --- " * 8 + "|"]
    runs = [*long, *curve_partners(long, records)]
    for r in sorted(runs, key=lambda r: (list(RECIPE_ROWS).index(r["dataset"]),
                                         r["train_steps"], r["model"] != "maven")):
        step, err = min(step_curve(r), key=lambda e: e[1])
        other = [x for x in runs if x["dataset"] == r["dataset"] and x["seed"] == r["seed"]
                 and x["train_steps"] == r["train_steps"] and x["model"] == "mgn"]
        ratio = (" / ".join(f"{r[k]['pos'] / other[0][k]['pos']:.2f}"
                            for k in ("rmse_50", "rmse_all"))
                 if r["model"] == "maven" and other else "")
        row = label(r["model"], r.get("scripted_fit", False), r.get("variant", ""))
        lines.append(f"| {r['dataset']} | `{row}` | {r['train_steps']} | {r['seed']} | "
                     f"{err:.2f} ({step}) | {_sig([r['rmse_50']['pos']])} | "
                     f"{_sig([r['rmse_all']['pos']])} | {ratio} |")
    if plot:
        lines += ["", f"![validation rollout error vs training steps, beyond the budget]({plot})"]
    return lines


def validation_score(rs: Sequence[dict]) -> float | None:
    """Mean over seeds of the chosen checkpoint's validation score (the lowest of each run's
    `score_curve`); None when a run has no score curve (older result files)."""
    best = [min(v for _, v in r["score_curve"]) for r in rs if r.get("score_curve")]
    return float(np.mean(best)) if best and len(best) == len(rs) else None


def table1_rows(records: Sequence[dict]) -> dict[str, dict[str, tuple[str, list[dict]]]]:
    """{model: {family: (row, its records)}}: per model of the paper's Table 1 and family, the
    study row with at least 3 seeds and the lowest mean validation score (rows are chosen on
    the validation split, never on the test split the table shows)."""
    best: dict[tuple[str, str], tuple[float, str, list[dict]]] = {}
    for dataset in sorted({r["dataset"] for r in records}):
        for row, rs in by_model([r for r in records if r["dataset"] == dataset]).items():
            key, score = (rs[0]["model"], dataset), validation_score(rs)
            if key[0] in PAPER_TABLE1 and len(rs) >= 3 and score is not None and (
                    key not in best or score < best[key][0]):
                best[key] = (score, row, rs)
    return {m: {d: (row, rs) for (model, d), (_, row, rs) in best.items() if model == m}
            for m in PAPER_TABLE1 if any(model == m for model, _ in best)}


def _paper_cell(mean: float, std: float) -> str:
    """A paper value with the digits the paper prints (thousands grouped)."""
    spec = lambda v: ",.0f" if v >= 1000 else "g"
    return f"{mean:{spec(mean)}} ± {std:{spec(std)}}"


def _sig(values: Sequence[float]) -> str:
    """'mean ± std' over seeds at about 3 significant digits of the mean (bare for one seed)."""
    m, s = mean_std(values)
    spec = ",.0f" if abs(m) >= 100 else ".1f" if abs(m) >= 10 else ".2f" if abs(m) >= 1 else ".3f"
    return f"{m:{spec}} ± {s:{spec}}" if len(values) > 1 else f"{m:{spec}}"


def table1_section(records: Sequence[dict]) -> list[str]:
    """The families side by side in the layout of the paper's Table 1 (families as columns),
    this study's rows above the paper's own numbers."""
    free = model_free(records)
    chosen = table1_rows(records)
    head = " | ".join(f"{d} {f}" for d, f in TABLE1_COLUMNS)
    lines = [
        "## The families side by side (the layout of the paper's Table 1)",
        "",
        "Errors x10³ (positions in the dataset's length unit: mbd mm, dp and cg m; stress: mbd "
        "MPa, dp Pa; docs/metrics.md), mean ± std over 3 or more seeds; per model and family the "
        "study row with the lowest mean validation score (named below the table). The paper's "
        "numbers are on its own datasets: the generated families here are smaller scenes and "
        "shorter trajectories from this project's FEM generator, trained for hundreds of steps "
        "on 2 CPU cores instead of 1M steps on a GPU, so the values are not comparable across "
        "the two halves; the ordering of the models and each model's ratio to the best "
        "model-free predictor are. A blank cell: no such row yet.",
        "",
        f"| model | rollout | {head} |",
        "| --- " * (2 + len(TABLE1_COLUMNS)) + "|",
    ]
    for model, families in chosen.items():
        for key, horizon in (("rmse_50", "50"), ("rmse_all", "ALL")):
            cells = []
            for d, f in TABLE1_COLUMNS:
                rs = families.get(d, (None, []))[1]
                cells.append(_sig([r[key][f] for r in rs]) if rs and f in rs[0][key] else "")
            lines.append(f"| {model} | {horizon} | " + " | ".join(cells) + " |")
    for predictor in FREE_LABELS:
        for key, horizon in (("rmse_50", "50"), ("rmse_all", "ALL")):
            cells = [_sig([free[d][predictor][key][f]])
                     if predictor in free.get(d, {}) and f in free[d][predictor][key] else ""
                     for d, f in TABLE1_COLUMNS]
            lines.append(f"| {FREE_LABELS[predictor]} | {horizon} | " + " | ".join(cells) + " |")
    for model in chosen:
        for key, horizon in (("rmse_50", "50"), ("rmse_all", "ALL")):
            cells = [_paper_cell(*v) for v in PAPER_TABLE1[model][key]]
            lines.append(f"| paper: {model} | {horizon} | " + " | ".join(cells) + " |")
    lines += ["", "Rows chosen: " + "; ".join(
        f"{model}: " + ", ".join(f"{d} `{row}`" for d, (row, _) in sorted(fam.items()))
        for model, fam in chosen.items()) + "." if chosen else "No row has 3 seeds yet."]
    return lines


def row_command(rs: Sequence[dict], commands: Sequence[str]) -> str:
    """The recorded study command that trained a row (its model among `--models`, its variant,
    its scripted fit); else the `experiments.train` command of its first run."""
    r = rs[0]
    for command in commands:
        words = shlex.split(command)
        opt = {k: v for k, v in zip(words, words[1:]) if k.startswith("--")}
        if (r["model"] in opt.get("--models", "").split(",")
                and opt.get("--variant", "") == r.get("variant", "")
                and opt.get("--scripted-fit") == ("on" if r.get("scripted_fit") else "off")):
            return command
    return r["command"]


def current_section(records: Sequence[dict], studies: dict[str, dict]) -> list[str]:
    """The page's first screen: per family the row of its default configuration (DEFAULT_ROWS),
    its position error next to the better model-free predictor, the command that reproduces it."""
    lines = ["## Current state: each family's default", "",
             "The row that measured each family's default configuration (`make train "
             "DATASET=<family>`: MAVEN at the `small` preset, `experiments.configs`), mean ± std "
             "over seeds, next to the better model-free predictor of the same test frames; "
             "position RMSE x10³ (mbd mm, dp and cg m). `trained at`: the commit its runs "
             "recorded (`provenance` in docs/study/<run>.json; runs from before that record "
             "have none).", "",
             "| family | default row | seeds | pos 50 | pos ALL | best model-free, 50 / ALL | "
             "ratio 50 / ALL | trained at |", "| --- " * 8 + "|"]
    commands = []
    for dataset, study in studies.items():
        row = DEFAULT_ROWS.get(dataset)
        rs = by_model([r for r in records if r["dataset"] == dataset]).get(row)
        if not rs:
            lines.append(f"| {dataset} | `{row}`: no runs yet | | | | | | |")
            continue
        free = model_free(rs)[dataset]
        cells = []
        for key in ("rmse_50", "rmse_all"):
            best = best_of(free, key, "pos")
            names = " = ".join(FREE_LABELS[p] for p, v in free.items() if v[key]["pos"] == best)
            cells.append((_sig([best]), names, np.mean([r[key]["pos"] for r in rs]) / best))
        (b50, n50, r50), (ball, nall, rall) = cells
        free_cell = (f"{b50} / {ball} ({n50})" if n50 == nall
                     else f"{b50} ({n50}) / {ball} ({nall})")
        commits = sorted({(r.get("provenance") or {}).get("commit") or "" for r in rs})
        at = ", ".join(f"`{c[:7]}`" for c in commits if c) or "not recorded"
        lines.append(f"| {dataset} | `{row}` | {len(rs)} | "
                     f"{_sig([r['rmse_50']['pos'] for r in rs])} | "
                     f"{_sig([r['rmse_all']['pos'] for r in rs])} | {free_cell} | "
                     f"{r50:.2f} / {rall:.2f} | {at} |")
        commands.append(row_command(rs, study["commands"]))
    return lines + ["", "The commands that train these rows (one run per seed; `make train "
                    "DATASET=<family>` trains seed 0's configuration):", "", "```sh",
                    *commands, "```"]


def recipe_section(records: Sequence[dict], studies: dict[str, dict]) -> list[str]:
    """Per family MAVEN's and MGN's rows of one recipe (RECIPE_ROWS): seeds, parameters,
    position errors, MAVEN / MGN of the means, and the paired whole-rollout comparison."""
    lines = ["## MAVEN against MGN at one recipe", "",
             "Per family the two rows trained with the same overrides (everything but the model "
             "the same: target, noise, pushforward, steps, microbatch, the checkpoint rule), "
             "mean ± std over seeds, position RMSE x10³; `paired`: over (seed, test trajectory) "
             "pairs, how often MAVEN's whole-rollout error is the lower, and the geometric mean "
             "of MAVEN / MGN.", "",
             "| family | rows | seeds | params | pos 50 | pos ALL | MAVEN / MGN, 50 / ALL | "
             "paired |", "| --- " * 8 + "|"]
    for dataset in studies:
        suffix = RECIPE_ROWS.get(dataset)
        groups = by_model([r for r in records if r["dataset"] == dataset])
        maven, mgn = groups.get(f"maven{suffix}"), groups.get(f"mgn{suffix}")
        if suffix is None or not maven or not mgn:
            lines.append(f"| {dataset} | `maven{suffix}`, `mgn{suffix}`: not both trained yet "
                         "| | | | | | |")
            continue
        mean = lambda rs, k: np.mean([r[k]["pos"] for r in rs])  # noqa: E731
        ratio = " / ".join(f"{mean(maven, k) / mean(mgn, k):.2f}" for k in ("rmse_50", "rmse_all"))
        pair = paired(maven, mgn)
        pair = f"{pair[0]} of {pair[1]}, {pair[2]:.2f}" if pair else ""
        extra = {"maven": (dataset, ratio, pair), "mgn": ("", "", "")}
        for name, rs in (("maven", maven), ("mgn", mgn)):
            family, r_cell, p_cell = extra[name]
            lines.append(f"| {family} | `{name}{suffix}` | "
                         f"{', '.join(str(r['seed']) for r in rs)} | {rs[0]['num_params']:,} | "
                         f"{_sig([r['rmse_50']['pos'] for r in rs])} | "
                         f"{_sig([r['rmse_all']['pos'] for r in rs])} | {r_cell} | {p_cell} |")
    return lines


def markdown(records: Sequence[dict], studies: dict[str, dict], plot: str | None,
             long: Sequence[dict] = (), long_plot: str | None = None) -> str:
    """docs/study.md: each family's default, MAVEN against MGN (and its longer curves), the
    families side by side, then one section per family (`studies`: {family: {"commands",
    "preset", "steps"}}, the budget and commands of each family's study)."""
    longer = long_section(long, records, long_plot)
    lines = ["# Seeded study", "",
             "Generated by `python -m experiments.research.study` from `docs/study/*.json`; do "
             "not edit by hand.", "", *current_section(records, studies), "",
             *recipe_section(records, studies), "", *(longer + [""] if longer else []),
             *table1_section(records)]
    if plot:
        lines += ["", f"![validation rollout error vs training minutes, per family]({plot})"]
    for dataset, study in studies.items():
        rs = [r for r in records if r["dataset"] == dataset]
        if rs:
            lines += ["", *family_section(rs, study["commands"])]
    return "\n".join(lines) + "\n"


def study_json(records: Sequence[dict], studies: dict[str, dict]) -> dict:
    """docs/study.json (schema: docs/metrics.md) without its `provenance`."""
    keys = ("model", "dataset", "seed", "latent", "layers", "num_params", "train_steps",
            "train_minutes", "ms_per_step", "rmse_50", "rmse_all")
    free = model_free(records)
    extra = ("contact_capacity", "contact_overflow_steps", "contact_overflow_pairs")
    return {"runs": [{**{k: r[k] for k in keys}, "scripted_fit": r.get("scripted_fit", False),
                      "variant": r.get("variant", ""), **{k: r.get(k) for k in extra}}
                     for r in records],
            "constant_velocity": {d: p["constant_velocity"] for d, p in free.items()},
            "model_free": free, "studies": studies}


def studied_records(results: Path, studies: dict[str, dict]) -> list[dict]:
    """The result records of every family's study budget (`studies`), in the families' order."""
    return [r for d, st in studies.items()
            for r in load_results(results, d, st["preset"], st["steps"])]


def write_report(records: Sequence[dict], docs: Path, studies: dict[str, dict],
                 command: str = "python -m experiments.research.study") -> None:
    """docs/study.json (schema: docs/metrics.md; `provenance`: the command, commit and the hash
    of the CODE the page describes) and docs/study.md (+ docs/study_curve.png and, with runs
    beyond a budget, docs/study_long_curve.png)."""
    study = {**study_json(records, studies), "provenance": provenance.record(CODE, command)}
    (docs / "study.json").write_text(json.dumps(study, indent=1) + "\n")
    plot = plot_curves(records, docs / CURVE_PLOT)
    long = long_records(docs / "study", studies)
    long_plot = plot_long_curves(long, records, docs / LONG_CURVE_PLOT)
    (docs / "study.md").write_text(markdown(records, studies, plot.name if plot else None,
                                            long, long_plot.name if long_plot else None))


def recorded_studies(docs: Path) -> dict[str, dict]:
    """The `studies` of an existing docs/study.json (none: {}); a file written before the list of
    commands holds its one `command` as that list."""
    path = docs / "study.json"
    studies = json.loads(path.read_text()).get("studies", {}) if path.exists() else {}
    for study in studies.values():
        if "command" in study:
            study["commands"] = [study.pop("command")]
    return studies


def study_commands(recorded: dict, command: str | None, preset: str, steps: int) -> list[str]:
    """The commands of a family's study at this budget: those recorded at the same preset and
    steps, then `command` (an invocation that trained; None for `--report-only`) if new."""
    same = recorded.get("preset") == preset and recorded.get("steps") == steps
    commands = list(recorded.get("commands", [])) if same else []
    return commands + [command] if command and command not in commands else commands


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default=DEFAULTS["dataset"],
                   help=f"one of {', '.join(known('dataset'))}")
    p.add_argument("--models", default=",".join(known("model")),
                   help="comma-separated models (default: all)")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    p.add_argument("--steps", type=int, default=None,
                   help="training steps of every run (default: the preset's)")
    p.add_argument("--preset", default=DEFAULTS["preset"],
                   help=f"one of {', '.join(known('preset'))}")
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default data/DATASET)")
    p.add_argument("--runs", type=Path, default=Path("runs/study"), help="run folders")
    p.add_argument("--docs", type=Path, default=Path("docs"), help="where study.{json,md} go")
    p.add_argument("--scripted-fit", choices=("on", "off"), default=None,
                   help="vertex inputs with each body's fit of the scripted motion "
                        "(model.scripted_fit; default: the dataset's, on for mbd)")
    p.add_argument("--variant", default="",
                   help="name of the runs' config overrides (a row of its own: model+NAME)")
    p.add_argument("--overrides", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides of the variant's runs (without --config.)")
    p.add_argument("--report-only", action="store_true", help="rebuild the pages, train nothing")
    a = p.parse_args(argv)
    if bool(a.variant) != bool(a.overrides):
        p.error("--variant NAME and --overrides KEY=VALUE ... go together")
    if a.variant and (a.variant == "fit" or not a.variant.replace("_", "").isalnum()):
        p.error(f"--variant {a.variant!r}: letters, digits and _ only, and not 'fit'")
    try:
        check_name("dataset", a.dataset)
        check_name("preset", a.preset)
        models = [check_name("model", m) for m in a.models.split(",") if m]
        seeds = [int(s) for s in a.seeds.split(",") if s]
    except ValueError as e:
        p.error(str(e))
    data = a.data or default_data_dir(a.dataset)
    try:  # the steps and the fit of the study's runs are those of the overridden config
        config = apply_overrides(get_config(a.dataset, DEFAULTS["model"], a.preset), a.overrides)
    except (ValueError, TypeError) as e:
        p.error(str(e))
    steps = a.steps or config.train.steps
    fit = config.model.scripted_fit if a.scripted_fit is None else a.scripted_fit == "on"
    results = a.docs / "study"
    if not a.report_only:
        for seed in seeds:  # all models of seed 0 first: a partial study compares models
            for model in models:
                run_one(a.dataset, model, a.preset, steps, seed, data, a.runs, results, fit,
                        a.variant, a.overrides)
    if not load_results(results, a.dataset, a.preset, steps):
        raise SystemExit(f"error: no study results in {results} for {a.dataset} at {steps} steps")
    command = (f"python -m experiments.research.study --dataset {a.dataset} "
               f"--models {','.join(models)} --seeds {','.join(map(str, seeds))} "
               f"--preset {a.preset} --steps {steps} --scripted-fit {'on' if fit else 'off'} "
               f"--data {data}")
    if a.variant:
        command += f" --variant {a.variant} --overrides {shlex.join(a.overrides)}"
    recorded = recorded_studies(a.docs)
    commands = study_commands(recorded.get(a.dataset, {}), None if a.report_only else command,
                              a.preset, steps)
    studies = {**recorded, a.dataset: {"commands": commands, "preset": a.preset, "steps": steps}}
    studies = {d: studies[d] for d in known("dataset") if d in studies}
    records = studied_records(results, studies)
    write_report(records, a.docs, studies,
                 provenance.command("experiments.research.study", argv))
    print(f"study: {a.docs / 'study.md'} ({len(records)} runs)")


if __name__ == "__main__":
    main()
