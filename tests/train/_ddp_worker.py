"""Run under ``torchrun``: train, then write this rank's weight digests to ``<out>/rank<r>.json``."""
import json
import sys
from pathlib import Path

from diffkfc.train import TrainConfig
from diffkfc.training.ddp import init_distributed
from diffkfc.training.loop import Trainer
from diffkfc.training.state import weights_digest


class _Shadow:  # weights_digest takes a module; EMA holds a state dict
    def __init__(self, sd):
        self._sd = sd

    def state_dict(self):
        return self._sd


def main() -> None:
    cfg = TrainConfig(**json.loads(sys.argv[1]))
    ctx = init_distributed(cfg.device)
    try:
        trainer = Trainer(cfg, ctx)
        path = trainer.run()
        record = {"rank": ctx.rank, "world_size": ctx.world_size, "step": trainer.step, "checkpoint": str(path),
                  "model": weights_digest(trainer.net), "ema": weights_digest(_Shadow(trainer.ema.state_dict())),
                  "ddp": type(trainer.model).__name__}
        (Path(cfg.out) / f"rank{ctx.rank}.json").write_text(json.dumps(record))
    finally:
        ctx.close()


if __name__ == "__main__":
    main()
