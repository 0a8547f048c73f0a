#!/usr/bin/env python3
"""Put a checkpoint's weights into a model of another, shape-compatible config.

    python scripts/change_model_config.py IN.pt CONFIG.yaml OUT.pt

Loads ``IN.pt``, builds ``ProjFusion(load_model_config(CONFIG.yaml))``, loads every weight
strictly (the shapes must match: e.g. only ``image_size`` differs, whose position embedding the
image encoder resamples at run time) and saves ``OUT.pt`` with the metadata of ``IN.pt`` minus its
confidence mapping (fitted for the other model). Used by config/experiments/.
"""
from __future__ import annotations

import argparse
import sys

from projfusion_core.checkpoint import load_checkpoint, save_checkpoint
from projfusion_core.config import load_model_config
from projfusion_core.models.projfusion import ProjFusion


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("config")
    ap.add_argument("out")
    args = ap.parse_args(argv)
    model, meta = load_checkpoint(args.checkpoint)
    new = ProjFusion(load_model_config(args.config))
    try:
        new.load_state_dict(model.state_dict(), strict=True)
    except RuntimeError as exc:
        print(f"{args.checkpoint} does not fit {args.config}: {exc}", file=sys.stderr)
        return 2
    meta = {k: v for k, v in dict(meta).items() if k != "confidence_mapping"}
    save_checkpoint(args.out, new, meta)
    print(f"{args.out}: {args.checkpoint}'s weights in {new.config.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
