"""The pure-PyTorch definitions of the diffkfc operators: :mod:`diffkfc.ops.reference`.

Kept as a name of its own for code that imports ``diffkfc.reference``.
"""
from .ops.reference import *  # noqa: F401,F403
from .ops.reference import __all__  # noqa: F401
