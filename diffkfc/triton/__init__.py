"""Triton kernels of diffkfc (GPU; on CPU under ``TRITON_INTERPRET=1``).

:mod:`diffkfc.triton.dma` holds the dilated mask attention and imports ``triton``; this
package itself imports nothing, so that :mod:`diffkfc.ops` can report a missing or broken
triton as a reason (the ``ImportError`` of ``from .triton import dma``), not a crash.
"""
