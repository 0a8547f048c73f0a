"""Fill a training config's scene cache in parallel shards, before training starts.

``python scripts/cache_scenes.py --config config/train_small_cpu_finetune.yaml
--shard 0 --shards 2`` renders the training and validation scenes with
``seed % shards == shard`` into ``data.cache_dir`` (the same files ``projfusion-train`` would
write, one process per core instead of one in all).
"""
from __future__ import annotations

import argparse
import sys

from projfusion_core.config import load_model_config
from projfusion_core.data.dataset import load_or_make_frames
from projfusion_core.train import frame_maker, load_train_config


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="training YAML with data.cache_dir set")
    ap.add_argument("--shard", type=int, default=0)
    ap.add_argument("--shards", type=int, default=1)
    args = ap.parse_args(argv)
    cfg = load_train_config(args.config)
    if not cfg.data.cache_dir:
        print(f"{args.config}: data.cache_dir is empty; nothing to cache", file=sys.stderr)
        return 2
    model_cfg = load_model_config(cfg.model)
    train_keys, val_keys, make = frame_maker(cfg.data, model_cfg)
    keys = [k for k in (*list(val_keys)[:cfg.val_frames], *train_keys)
            if hash(k) % args.shards == args.shard]
    load_or_make_frames(keys, make, model_cfg, cfg.data.cache_dir,
                        log=lambda m: print(f"shard {args.shard}: {m}", flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
