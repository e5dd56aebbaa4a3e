"""Triton kernels of diffkfc (GPU; on CPU under ``TRITON_INTERPRET=1``).

:mod:`diffkfc.triton.dma` holds the dilated mask attention and imports ``triton``; this
package itself imports nothing. :mod:`diffkfc.ops.backends.triton` imports ``dma`` on first
need (importing triton takes seconds) and reports a missing or broken triton as a reason
(the exception of that import), not a crash.
"""
