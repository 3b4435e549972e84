"""poetjax: POET co-optimising bipedal-walker morphology and controller, in JAX/Brax.

``poetjax.train(method, preset, seed, out, overrides, progress_fn)`` runs Static, RRI or POET in
one call (``poetjax.run.train``, imported on first use so that ``import poetjax`` stays cheap).
Layers (docs/design.md): morphology/terrain/walker (body and world) -> env/policy/evaluate
(episode) -> ga/es (search) -> poet/curricula (methods) -> run/checkpoint/analysis/render.
"""

__version__ = "0.1.0"
__all__ = ["train"]


def __getattr__(name):
    if name == "train":
        from poetjax.run.train import train

        return train
    raise AttributeError(f"module 'poetjax' has no attribute {name!r}")
