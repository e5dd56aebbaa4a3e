"""diffkfc — DiffKFC: text-driven human motion diffusion with keyframes collaborated.

Submodules are imported on demand: ``diffkfc.ops`` (compiled operators), ``diffkfc.data``,
``diffkfc.model``, ``diffkfc.diffusion``, ``diffkfc.sampling``, ``diffkfc.io``,
``diffkfc.metrics``, ``diffkfc.train`` and the command line ``diffkfc.cli``.
"""
__version__ = "0.1.0"
