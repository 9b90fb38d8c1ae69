"""`experiments.research.docs_check` (`make docs-check`) on synthetic pages in a tmp checkout: pages
written by their generators pass; a page whose JSON changed, and a JSON whose recorded code hash
is not the code's now (or that has no record), fail with one line naming the page. The real
docs are not checked here: they go stale whenever the code they time changes."""

from __future__ import annotations

import json

import pytest

from experiments.research import docs_check, provenance, study
from experiments.research.benchmark import report, scaling

STUDIES = {"mbd": {"commands": ["python -m experiments.research.study --dataset mbd --models "
                                "maven --seeds 0,1,2 --preset small --steps 10 --scripted-fit on "
                                "--data data/mbd --variant base --overrides x=1"],
                   "preset": "small", "steps": 10}}


def _run(seed: int, pos50: float) -> dict:
    return {"model": "maven", "dataset": "mbd", "seed": seed, "preset": "small", "latent": 32,
            "layers": 3, "num_params": 1000, "train_steps": 10, "train_minutes": 1.0,
            "ms_per_step": 5.0, "rmse_50": {"pos": pos50}, "rmse_all": {"pos": 4 * pos50},
            "baseline_rmse_50": {"pos": 100.0}, "baseline_rmse_all": {"pos": 400.0},
            "num_trajectories": 12, "device": "cpu (1 device)", "curve": [[0.5, 300.0]],
            "scripted_fit": True, "variant": "base", "overrides": ["x=1"],
            "command": "python -m experiments.train ..."}


def _bench() -> dict:
    return {"created": "2026-12-24 10:00:00 UTC", "command": "python -m "
            "experiments.research.benchmark --quick", "device": "CPU, 2 cores", "jax_version":
            "0.10.2", "backend": "cpu", "options": {"train_batch": 8}, "matmul_gflops":
            {"square_8192x1024x1024": 185.2}, "matmul_limit_probe": "square_8192x1024x1024",
            "fem": {}, "records": [], "targets": {},
            "provenance": provenance.record(report.CODE, "python -m ...benchmark --quick")}


def _scaling() -> dict:
    return {"created": "2026-12-24 10:00:00 UTC", "command": "python -m "
            "experiments.research.benchmark.scaling --quick", "device": "CPU, 2 cores",
            "jax_version": "0.10.2", "backend": "cpu", "options": scaling.Options()._asdict(),
            "machine": {"cpu_count": 2, "cores": 2, "threads": "", "load_before": 1.0,
                        "load_after": 1.0}, "sizes": [], **scaling.analyse([]),
            "provenance": provenance.record(scaling.CODE, "python -m ...scaling --quick")}


@pytest.fixture
def root(tmp_path, monkeypatch):
    """A checkout with the code both pages describe and both pages written by their writers."""
    for name in ("models/maven.py", "features.py", "simulator.py", "mesh.py", "io.py"):
        (tmp_path / "maven_jax" / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "maven_jax" / name).write_text(f"# {name}\n")
    monkeypatch.setattr(provenance, "ROOT", tmp_path)
    docs = tmp_path / "docs"
    (docs / "study").mkdir(parents=True)
    for seed in range(3):
        (docs / "study" / f"mbd-maven+fit+base-small-10-s{seed}.json").write_text(
            json.dumps(_run(seed, 50.0 + seed)))
    study.write_report(study.studied_records(docs / "study", STUDIES), docs, STUDIES)
    report.write_outputs(_bench(), docs / "benchmarks.json", docs / "benchmarks.md")
    scaling.write_outputs(_scaling(), tmp_path / scaling.OUT_JSON, tmp_path / scaling.OUT_MD,
                          tmp_path / scaling.OUT_PNG)
    return tmp_path


def test_pages_written_by_their_generators_pass(root, capsys):
    assert docs_check.check(root) == []
    assert docs_check.main(["--root", str(root)]) == 0
    assert capsys.readouterr().out == "docs-check: docs/study.md, docs/benchmarks.md, " \
                                      "docs/benchmarks_scaling.md in step and fresh\n"
    saved = json.loads((root / "docs" / "study.json").read_text())["provenance"]
    assert saved["code"] == {"patterns": list(study.CODE),
                             "sha256": provenance.code_hash(study.CODE, root)}
    assert saved["commit"] is None  # tmp_path is no git checkout
    # the generated first screen names the default row and its command
    page = (root / "docs" / "study.md").read_text()
    assert "| mbd | `maven+fit+base` | 3 | 51.0 ± 1.0 | 204 ± 4 | 100 / 400 " \
           "(constant velocity) | 0.51 / 0.51 | not recorded |" in page
    assert STUDIES["mbd"]["commands"][0] in page


def test_a_page_whose_json_changed_fails(root, capsys):
    run = root / "docs" / "study" / "mbd-maven+fit+base-small-10-s1.json"
    run.write_text(json.dumps(_run(1, 70.0)))  # a run re-measured, the pages not rebuilt
    bench = root / "docs" / "benchmarks.json"
    result = json.loads(bench.read_text())
    result["matmul_gflops"]["square_8192x1024x1024"] = 99.0
    bench.write_text(json.dumps(result))
    problems = docs_check.check(root)
    assert problems == [
        "docs/study.json: out of step with docs/study/*.json; regenerate with `python -m "
        "experiments.research.study --report-only`",
        "docs/study.md: out of step with docs/study.json and docs/study/*.json: the render "
        "differs at line 11 (page 'e` | 3 | 51.0 ± 1.0 | 204 ± 4 | 100 / 40', render 'e` | 3 | "
        "57.3 ± 11.0 | 229 ± 44 | 100 / ')",
        "docs/benchmarks.md: out of step with docs/benchmarks.json and docs/study.json "
        "(`python -m experiments.research.benchmark --report-only`): the render differs at line "
        "17 (page '24x1024 | 185.2 |', render '24x1024 | 99.0 |')"]
    assert docs_check.main(["--root", str(root)]) == 1
    assert capsys.readouterr().out.splitlines() == problems


def test_a_json_whose_code_hash_differs_is_stale(root):
    (root / "maven_jax" / "io.py").write_text("# changed\n")  # timed by none
    assert docs_check.check(root) == []
    (root / "maven_jax" / "mesh.py").write_text("# changed\n")  # timed by the benchmarks only
    line, scaling_line = docs_check.check(root)
    assert line.startswith("docs/benchmarks.json: stale: maven_jax/**/*.py (not maven_jax/io.py) "
                           "changed since an unrecorded commit (code sha256 ")
    assert line.endswith("regenerate with `make bench QUICK=1`")
    assert scaling_line.startswith("docs/benchmarks_scaling.json: stale: maven_jax/**/*.py, "
                                   "data_tools/fem/*.py, data_tools/scenes/mbd.py (not "
                                   "maven_jax/io.py) changed since")
    assert scaling_line.endswith("regenerate with `make bench-scaling QUICK=1`")
    (root / "maven_jax" / "models" / "maven.py").write_text("# changed\n")
    study_line, _, _ = docs_check.check(root)
    recorded = json.loads((root / "docs" / "study.json").read_text())["provenance"]["code"]
    assert study_line == (
        "docs/study.json: stale: maven_jax/models/*.py, maven_jax/features.py, "
        f"maven_jax/simulator.py changed since an unrecorded commit (code sha256 "
        f"{recorded['sha256'][:12]}, now {provenance.code_hash(study.CODE, root)[:12]}); "
        "regenerate with `python -m experiments.research.study --report-only` (after "
        "retraining the rows the change touches: `make study`)")


def test_the_solvers_scene_is_timed_by_the_scaling_study_only(root):
    (root / "data_tools" / "scenes").mkdir(parents=True)
    (root / "data_tools" / "scenes" / "mbd.py").write_text("# the refined bar\n")
    [line] = docs_check.check(root)
    assert line.startswith("docs/benchmarks_scaling.json: stale: ")


def test_a_json_without_a_code_record_is_stale(root):
    bench = root / "docs" / "benchmarks.json"
    result = json.loads(bench.read_text())
    del result["provenance"]
    bench.write_text(json.dumps(result))
    assert docs_check.check(root) == [
        "docs/benchmarks.json: stale: no record of the code it was made with "
        "(provenance.code); regenerate with `make bench QUICK=1`"]


def test_code_hash_sees_an_added_a_renamed_and_an_edited_file(tmp_path):
    (tmp_path / "a.py").write_text("x = 1\n")
    before = provenance.code_hash(["*.py"], tmp_path)
    assert provenance.code_hash(["*.py"], tmp_path) == before
    (tmp_path / "b.py").write_text("")
    added = provenance.code_hash(["*.py"], tmp_path)
    (tmp_path / "b.py").rename(tmp_path / "c.py")
    renamed = provenance.code_hash(["*.py"], tmp_path)
    (tmp_path / "a.py").write_text("x = 2\n")
    assert len({before, added, renamed, provenance.code_hash(["*.py"], tmp_path)}) == 4


def test_a_left_out_file_is_not_hashed(tmp_path):
    """"!pattern" leaves its files out: editing one keeps the hash, editing another changes it;
    the hash is that of the other files alone."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    (tmp_path / "pkg" / "io.py").write_text("y = 1\n")
    patterns = ["pkg/*.py", "!pkg/io.py"]
    assert provenance.source_files(patterns, tmp_path) == [tmp_path / "pkg" / "a.py"]
    before = provenance.code_hash(patterns, tmp_path)
    (tmp_path / "pkg" / "io.py").write_text("y = 2\n")
    assert provenance.code_hash(patterns, tmp_path) == before
    (tmp_path / "pkg" / "a.py").write_text("x = 2\n")
    assert provenance.code_hash(patterns, tmp_path) != before
    (tmp_path / "pkg" / "io.py").unlink()
    assert provenance.code_hash(patterns, tmp_path) == provenance.code_hash(["pkg/*.py"],
                                                                            tmp_path)


def test_a_command_is_written_as_a_shell_would_run_it():
    assert provenance.command("experiments.research.study", ["--dataset", "cg", "--overrides",
                                                             "a=1 b"]) == \
        "python -m experiments.research.study --dataset cg --overrides 'a=1 b'"
