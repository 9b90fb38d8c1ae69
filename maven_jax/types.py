"""Codes and names shared by the dataset format and the models (no numpy, no jax): what a
vertex is and which physical fields a scene may carry. The model code imports this module, not
the on-disk dataset module `maven_jax.data`."""

from __future__ import annotations

import enum


class NodeType(enum.IntEnum):
    """Vertex codes (MeshGraphNets convention). Kinematic = OBSTACLE or HANDLE."""

    NORMAL = 0
    OBSTACLE = 1
    HANDLE = 3


NODE_TYPES = {t.name: int(t) for t in NodeType}  # name -> code, as written into meta.json

# Per-vertex physical fields a dataset may hold besides positions, in the order the models
# stack them (`DataSpec.fields` is a subset in this order).
PHYSICAL_FIELDS = ("stress", "peeq")
