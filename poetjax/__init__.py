"""poetjax: POET co-optimising bipedal-walker morphology and controller, in JAX/Brax.

Layers (see docs/design.md): morphology/terrain/walker (body and world) -> env/policy/evaluate
(episode) -> ga (search) -> poet/curricula (curricula) -> checkpoint/analysis/render (run and study).
"""

__version__ = "0.1.0"
