"""Experiment configurations (ml_collections); everything lives in `base.py`."""

from experiments.configs.base import (
    DATASETS,
    MODELS,
    PRESETS,
    RESUMABLE_KEYS,
    apply_overrides,
    check_name,
    config_from_dict,
    flatten,
    get_config,
    known,
)

__all__ = [
    "DATASETS", "MODELS", "PRESETS", "RESUMABLE_KEYS", "apply_overrides", "check_name",
    "config_from_dict", "flatten", "get_config", "known",
]
