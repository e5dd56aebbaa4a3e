"""Sampling tests run tiny models: one intra-op thread avoids oversubscription on busy CI hosts."""
import torch

torch.set_num_threads(1)
