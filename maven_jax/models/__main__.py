"""`python -m maven_jax.models`: one line per registered model (name, paper width, search)."""

from maven_jax.models import REGISTRY

for m in REGISTRY.values():
    print(f"  {m.name:8s} latent {m.latent:3d}  {m.search:11s}  {m.description}")
