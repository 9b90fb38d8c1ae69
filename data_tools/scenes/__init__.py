"""Scene families of the ground-truth generator: `mbd`, `dp`, `cg`.

Each family module provides `PRESETS`, `sample_params(rng, preset) -> dict` and
`build(params) -> SceneSpec`; `common.simulate(spec)` turns a spec into a trajectory. The fields
each family stores are `data_tools.families.OUTPUTS`.
"""
