"""Experiment configurations (ml_collections); everything lives in `base.py`."""

from experiments.configs.base import (
    ADDED_KEYS,
    DATASETS,
    DEFAULTS,
    MODELS,
    PRESETS,
    RESUMABLE_KEYS,
    SCRIPTED_FIT,
    TARGET,
    apply_overrides,
    check_name,
    config_from_dict,
    dataset_family,
    flatten,
    get_config,
    known,
)

__all__ = [
    "ADDED_KEYS", "DATASETS", "DEFAULTS", "MODELS", "PRESETS", "RESUMABLE_KEYS", "SCRIPTED_FIT",
    "TARGET", "apply_overrides", "check_name", "config_from_dict", "dataset_family", "flatten",
    "get_config", "known",
]
