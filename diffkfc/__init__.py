"""diffkfc — DiffKFC: text-driven human motion diffusion with keyframes collaborated.

Submodules are imported on demand: ``diffkfc.ops`` (compiled operators), ``diffkfc.data``,
``diffkfc.model``, ``diffkfc.diffusion``, ``diffkfc.sampling``, ``diffkfc.io``,
``diffkfc.metrics``, ``diffkfc.train`` and the command line ``diffkfc.cli``.
"""
__version__ = "0.1.0"


def __getattr__(name: str):
    # ``diffkfc.sample(...)`` is the sampling API (:func:`diffkfc.sampling.sample`),
    # imported on first use so that ``import diffkfc`` stays light.
    if name == "sample":
        from .sampling import sample

        return sample
    raise AttributeError(f"module 'diffkfc' has no attribute {name!r}")
