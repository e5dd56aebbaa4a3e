"""Run under ``torchrun``: train with DDP, then write this rank's weight digest.

    torchrun --nproc_per_node=N scripts/ddp_digest.py '<TrainConfig JSON>'

Each rank writes ``<out>/rank<r>.json`` with the digests of its model and EMA weights, so
a checker can assert that every rank holds identical weights after training.
"""
import json
import sys
from pathlib import Path

from diffkfc.train import TrainConfig
from diffkfc.training.ddp import init_distributed
from diffkfc.training.loop import Trainer
from diffkfc.training.state import weights_digest


class _StateDict:  # weights_digest takes a module; the EMA holds a state dict
    def __init__(self, sd):
        self._sd = sd

    def state_dict(self):
        return self._sd


def main() -> None:
    cfg = TrainConfig(**json.loads(sys.argv[1]))
    ctx = init_distributed(cfg.device)
    try:
        trainer = Trainer(cfg, ctx)
        trainer.run()
        record = {"rank": ctx.rank, "world_size": ctx.world_size, "step": trainer.step,
                  "model": weights_digest(trainer.net), "ema": weights_digest(_StateDict(trainer.ema.state_dict()))}
        (Path(cfg.out) / f"rank{ctx.rank}.json").write_text(json.dumps(record))
    finally:
        ctx.close()


if __name__ == "__main__":
    main()
