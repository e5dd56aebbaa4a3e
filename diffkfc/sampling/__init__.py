"""Sampling: the loop (:func:`sample`, :class:`Sampler`), guidance, keyframe sources, jobs.

``diffkfc sample`` (:mod:`diffkfc.cli.sample`) is the command line over it and
:mod:`diffkfc.sampling.jobs` runs sharded, resumable batches of jobs.
"""
from .sampler import Sampler, check_inputs, make_scheduler, sample
from .settings import MODES, SAMPLERS, TG_MODES, SampleResult, SampleSettings

__all__ = ["sample", "Sampler", "SampleSettings", "SampleResult", "make_scheduler", "check_inputs",
           "SAMPLERS", "MODES", "TG_MODES"]
