"""Train under ``torchrun`` and write each rank's weight digests (the identical-weights check).

    torchrun --nproc_per_node=N -m diffkfc.training.digest '<TrainConfig JSON>'

Each rank writes ``<out>/rank<r>.json``: rank, world size, final step, the DDP wrapper's
class name and the SHA-256 digests of its model and EMA weights. Used by the DDP tests
and by ``scripts/multigpu_check.sh``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from .config import TrainConfig
from .ddp import init_distributed
from .loop import Trainer
from .state import weights_digest


class _StateDict:  # weights_digest takes a module; the EMA holds a state dict
    def __init__(self, sd):
        self._sd = sd

    def state_dict(self):
        return self._sd


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    cfg = TrainConfig(**json.loads(argv[0]))
    ctx = init_distributed(cfg.device)
    try:
        trainer = Trainer(cfg, ctx)
        trainer.run()
        record = {"rank": ctx.rank, "world_size": ctx.world_size, "step": trainer.step,
                  "ddp": type(trainer.model).__name__, "model": weights_digest(trainer.net),
                  "ema": weights_digest(_StateDict(trainer.ema.state_dict()))}
        (Path(cfg.out) / f"rank{ctx.rank}.json").write_text(json.dumps(record))
    finally:
        ctx.close()


if __name__ == "__main__":
    main()
