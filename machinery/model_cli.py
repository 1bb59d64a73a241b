"""Machinery, not the thesis: model.py's command line (keys, params, check; the demo is model.py's own), a user's
mistake reported in one line with exit code 2. The model's class is passed in: model.py imports this module."""
import argparse
import sys

import torch

from machinery.checkpoints import CheckpointError
from machinery.hub import load_xvla
from machinery.tokenizers import pad_batch


def _meta(model_class, preset):                                      # model.build_meta, for a preset name
    with torch.device("meta"):
        return model_class(model_class.config_class.preset(preset))


def _run(args, model_class, demo):
    if args.cmd == "keys":
        for name, t in _meta(model_class, args.preset).hub_state_dict().items():
            print(f"{name} [{', '.join(str(d) for d in t.shape)}]")
    elif args.cmd == "params":
        m = _meta(model_class, args.preset)
        n, nb = m.num_parameters(), sum(b.numel() for b in m.buffers())
        print(f"{args.preset}: {n:,} parameters + {nb:,} buffer elements = {n + nb:,} file elements")
    elif args.cmd == "demo":
        demo()
    else:
        model, _ = load_xvla(args.path, model_class)
        cfg, B = model.cfg, 1
        ids = pad_batch([[cfg.bos_token_id, cfg.eos_token_id]], cfg.max_text_len, cfg.pad_token_id)   # empty text
        a = model.generate_actions(ids, torch.randn(B, cfg.num_views, 3, cfg.image_size, cfg.image_size),
                                   torch.ones(B, cfg.num_views, dtype=torch.bool), torch.zeros(B, dtype=torch.long),
                                   torch.zeros(B, cfg.proprio_dim))
        print(f"{args.path}: loaded strictly, {model.num_parameters():,} parameters; sample {tuple(a.shape)}")


def model_cli(argv, model_class, presets, demo):
    """model.py's command line: model_class (model.XVLA), its PRESETS, its demo function."""
    ap = argparse.ArgumentParser(description="X-VLA model: inspect presets, run a demo, check a checkpoint.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("keys", help="print the hub-layout state dict, one `key [d0, d1, ...]` line per tensor")
    k.add_argument("--preset", default="full", choices=sorted(presets), help="which architecture to enumerate")
    p = sub.add_parser("params", help="print parameter and buffer counts (built on the meta device)")
    p.add_argument("--preset", default="full", choices=sorted(presets), help="which architecture to count")
    sub.add_parser("demo", help="tiny preset: one forward pass and one 10-step sample on random inputs")
    c = sub.add_parser("check", help="strict-load a checkpoint folder and sample once on random inputs")
    c.add_argument("path", help="folder with model.safetensors and config.json")
    args = ap.parse_args(argv)
    try:
        _run(args, model_class, demo)
    except (FileNotFoundError, CheckpointError, ValueError) as e:         # a user's mistake: one line, exit code 2
        print(f"model.py {args.cmd}: {e}", file=sys.stderr)
        sys.exit(2)
