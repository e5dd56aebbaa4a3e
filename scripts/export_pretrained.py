"""Write an inference-only copy of a training checkpoint (the form the package ships).

    python scripts/export_pretrained.py CHECKPOINT_DIR OUT_DIR [--fp16] [--model-id ID] [--note TEXT]

OUT_DIR gets ``config.json`` (the checkpoint's, with machine-specific paths dropped and a
``model_id``) and ``ema.safetensors`` (the EMA weights, optionally stored as float16;
they are cast back to the model's dtype on load). Optimizer and RNG state are left out.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from safetensors.torch import load_file, save_file

from diffkfc.io import atomic_write, atomic_write_text
from diffkfc.model.checkpoint import load_checkpoint


def export(ckpt: Path, out: Path, *, fp16: bool, model_id: str, note: str) -> Path:
    load_checkpoint(ckpt)  # refuses a corrupt or mismatched checkpoint before anything is written
    config = json.loads((ckpt / "config.json").read_text())
    train = dict(config.get("train") or {})
    for key in ("data", "out", "resume"):
        train.pop(key, None)
    config.update(train=train, model_id=model_id, note=note, dataset=Path(str(config.get("dataset", ""))).name,
                  text_cache=None)
    ema = load_file(str(ckpt / "ema.safetensors"))
    if fp16:
        ema = {k: v.half() if v.is_floating_point() else v for k, v in ema.items()}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "ema.safetensors", lambda p: save_file(ema, str(p), metadata={"format": "pt"}))
    atomic_write_text(out / "config.json", json.dumps(config, indent=1) + "\n")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--fp16", action="store_true", help="store the weights as float16 (half the size)")
    p.add_argument("--model-id", default=None, help="recorded in every output sampled with it")
    p.add_argument("--note", default="", help="how it was trained (kept in config.json)")
    args = p.parse_args(argv)
    model_id = args.model_id or args.checkpoint.resolve().name
    print(export(args.checkpoint, args.out, fp16=args.fp16, model_id=model_id, note=args.note))
    return 0


if __name__ == "__main__":
    sys.exit(main())
