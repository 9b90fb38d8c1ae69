"""Speed benchmark: learned models against the machine's matmul limit and the ground-truth solver.

`python -m experiments.research.benchmark [--quick]` (`make bench [QUICK=1]`) writes
`docs/benchmarks.json` and `docs/benchmarks.md` with, per (model, scene), the figures listed in
`report.METHOD` (measured in one process; times are reported, never asserted). Modules, each
importing only those before it: `scenes` (synthetic scenes at the sizes of the paper's datasets,
`SCENES`), `timing` (compile, medians, matmul probe, FLOPs, a step's parts), `report` (the
Markdown and the writers; each family's defaults' speed against their study error), `records`
(one record, the targets, the whole run), `scaling` (the ground-truth solver and the models on
the mbd bar refined 1-8x: `python -m experiments.research.benchmark.scaling`, its own page
docs/benchmarks_scaling.md), `__main__` (the command line). Nothing is imported here, so
`scenes` and `timing` load without the training code.
"""
