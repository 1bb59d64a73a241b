"""distill.py -- implicit stage 1 and its figures: visual-thought distillation on a frozen X-VLA (§7.2, §8.2, Eq. 38).

The reporting face of `train.py --regime implicit --stage 1` (L_total = L_guide, Eq. 38, with L_guide = sum_k
lambda_k D_k, Eq. 25, for several teachers): it runs exactly that training -- train.py's teacher targets, loop,
DDP, resume and run folder -- and then reports train / val loss like Tables 9-10 (beside the val loss of the best
input-independent prediction, the mean training target: how much of the fit is read from Z), draws Figure 8
(input, teacher tokens, decoded tokens in one shared 3-component PCA) and Figure 9 (target vs predicted sin / cos
maps with the corners localised from each). `train.py --regime implicit --stage 2 --init OUT` continues from it.

Teachers (--teacher, comma-separated for Eq. 25):
    oracle-dino       toy world: per-patch class histograms of the simulator's segmentation, fixed random projection
                      to D_T (experts.oracle_semantic_patch_features) -- an ORACLE, not DINOv2
    oracle-cedirnet   toy world: exact (sin, cos) maps toward the annotated cloth corners (CeDiRNet convention)
    dino              DINOv2 ViT-B/14 with the official weights (--dino-weights dinov2_vitb14_pretrain.pth)
    cedirnet          maps a real CeDiRNet produced, one file per frame (--cedirnet-maps DIR, experts.py format:
                      DIR/{episode_index:06d}_{frame_index:06d}.npy, frame_index = the recorded frame's index)

Run it:
    # fresh clone, toy world, tiny preset, CPU (about a minute): a tiny random-init X-VLA unless --init is given
    python distill.py --teacher oracle-cedirnet --task cloth-corner-fold --out runs/distill_ced
    python distill.py --teacher oracle-dino,oracle-cedirnet --data data_cache/ccf --init runs/base --out runs/dist
    # the thesis's runs (§7.2): DINOv2 4 layers / D_T 768 / FFN 8x, 3K steps; CeDiRNet 1 layer / 32x32, 2.5K steps
    python distill.py --preset thesis --teacher dino --dino-weights dinov2_vitb14_pretrain.pth \\
        --init CKPT_OF_TASK_BASELINE --data LEROBOT_DIR --out runs/dino_distill
    python distill.py --preset thesis --teacher cedirnet --cedirnet-maps MAPS_DIR --init CLOTH_BASELINE \\
        --data LEROBOT_DIR --out runs/ced_distill
    torchrun --standalone --nproc_per_node=8 distill.py --preset thesis ...   (--batch-size is the GLOBAL batch)
    add --resume to continue an interrupted run (train.py's exact resume)

Outputs in --out: train.py's run folder (model.safetensors with the frozen X-VLA unchanged and the decoders under
`decoder.<name>.`, config.json with a "distill" section, the train state, metrics.csv, val.json), results.json /
results.md (Table 9/10 rows), fig8_dino.png, fig9_cedirnet.png. The hyperparameters are train.py's implicit/1 row.

Choices where the thesis is silent (flagged): lambda_k = 1; the decoder cross-attends to all of Z, text padding
included (as X-VLA's action transformer does); the mean target is taken over frames spread evenly across the
training split; the hand-crafted localiser's threshold for predicted maps is 1.0 (half the perfect-field score of
2.0). Citations: bare "§7.2", "Eq. 25", "Table 9" are the thesis's; "facts E1.5" is a section of docs/facts.md.
"""
import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

import experts
import train
from decoder import prediction_loss
from machinery.files import write_atomic
from policy import to_device, to_uint8, make_tokenizer
from machinery.figures import diverging, grid_png, mark, panel, pca_rgb
from machinery.runs import read_metrics

TEACHERS = ("oracle-dino", "oracle-cedirnet", "dino", "cedirnet")


# ---- Figures 8 and 9 (PNG with pillow only; the drawing helpers: machinery/figures.py) ----

def figure8(images_u8, E, E_hat, grid, path, size=128):
    """Figure 8 style: input | teacher tokens | decoded tokens, all tokens in one shared PCA -> RGB."""
    gh, gw = grid
    colours = pca_rgb(list(E) + list(E_hat))
    tiles = [(c.reshape(gh, gw, 3) * 255).astype(np.uint8) for c in colours]
    rows = [[panel(images_u8[i], size), panel(tiles[i], size), panel(tiles[len(E) + i], size)]
            for i in range(len(E))]
    grid_png(rows, ["input", "teacher tokens (PCA)", "decoded tokens (PCA)"], path, size)


def figure9(images_u8, Y, Y_hat, path, size=128, threshold=1.0):
    """Figure 9 style: input | target sin | target cos | predicted sin | predicted cos, with corners localised by
    the hand-crafted CeDiRNet localiser (facts E1.5): target's in green, prediction's in yellow."""
    rows = []
    for i in range(len(Y)):
        hw = Y[i].shape[-2:]
        widths = tuple(w for w in (3, 9, 15, 21, 31, 51, 65) if w <= max(hw))  # facts E1.6: kernels <= map size
        c_t = experts.localize_corners(Y[i], widths=widths, threshold=threshold)
        c_p = experts.localize_corners(Y_hat[i], widths=widths, threshold=threshold)
        inp = mark(mark(panel(images_u8[i], size), c_t, hw, (0, 200, 0)), c_p, hw, (255, 210, 0))
        rows.append([inp] + [mark(panel(diverging(arr), size), pts, hw, (0, 0, 0))
                             for arr, pts in ((Y[i][0], c_t), (Y[i][1], c_t), (Y_hat[i][0], c_p), (Y_hat[i][1], c_p))])
    grid_png(rows, ["input + corners", "target sin", "target cos", "pred sin", "pred cos"], path, size)


# ---- Tables 9-10 and the figures from a finished stage-1 run ----

def spread(ds, n, B):
    """Up to n frames spread evenly over the dataset, collated in batches of about B."""
    idx = np.unique(np.linspace(0, len(ds) - 1, min(len(ds), n)).round().astype(int))
    chunks = np.array_split(idx, max(1, len(idx) // B))
    return [torch.utils.data.default_collate([ds[int(i)] for i in c]) for c in chunks]


@torch.no_grad()
def report(targs, policy, teachers_by_name, fig_rows):
    """Table 9/10 rows (results.json / results.md) and Figures 8/9 from train.py's run folder and final policy."""
    out, device = targs.out, next(policy.parameters()).device
    config = json.loads(Path(out, "config.json").read_text(encoding="utf-8"))
    train_set, val_set, _ = train.build_data(targs, policy.xvla.cfg, make_tokenizer(policy.xvla.cfg, out))
    val_set = val_set or train_set
    teachers = train.make_teachers(targs, policy, config, device)
    B, n = config["train"]["batch_size"], config["train"]["val_batches"]
    sums, n_train = {}, 0                       # the mean training target per decoder (frames spread over the split)
    for b in spread(train_set, B * n, B):
        for name, (Y, _) in teachers(b, device).items():
            sums[name] = sums.get(name, 0) + Y.double().sum(0)
        n_train += len(b["action"])
    prior, count = dict.fromkeys(sums, 0.0), 0  # ... and its loss on the held-out frames (Eq. 26 / 27)
    for b in spread(val_set, B * n, B):
        for name, (Y, V) in teachers(b, device).items():
            prior[name] += float(prediction_loss((sums[name] / n_train).float().expand_as(Y), Y, V)) * len(Y)
        count += len(b["action"])
    tr, va = read_metrics(out, "train"), read_metrics(out, "val")
    label = {"dino": "DINO Distillation", "cedirnet": "CeDiRNet Distillation"}
    rows = [{"regime": label[name], "teacher": t, "dataset": os.path.basename(os.path.normpath(targs.data)), "bs": B,
             "step": config["step"], "train_loss": tr[-1][f"guide_{name}"] if tr else float("nan"),
             "val_loss": va[-1][f"guide_{name}"] if va else float("nan"), "val_loss_mean_target": prior[name] / count}
            for name, t in teachers_by_name.items()]
    write_atomic(os.path.join(out, "results.json"), json.dumps(rows, indent=2))
    lines = ["| Regime | Teacher | Dataset | BS | Step | Train loss | Val loss | Val loss, mean target |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['regime']} | {r['teacher']} | {r['dataset']} | {r['bs']} | {r['step']} | {r['train_loss']:.4f} | "
              f"{r['val_loss']:.4f} | {r['val_loss_mean_target']:.4f} |" for r in rows]
    write_atomic(os.path.join(out, "results.md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    # Figures 8 / 9 on frames spread over the held-out split
    policy.eval()
    cpu = spread(val_set, fig_rows, fig_rows)[0]
    targets = teachers(cpu, device)
    _, tokens = policy.encode(to_device(cpu, device, config["domain_id"]), need_guide=True)
    imgs = to_uint8(cpu["images"][:, 0]).numpy()                             # primary view (B, S, S, 3)
    np_ = lambda x: x.float().cpu().numpy()
    for name, dec in policy.decoders.items():
        (Y, V), T = targets[name], tokens[name]
        if dec.head is None:                                                  # DINOv2: Y teacher tokens, T decoded
            figure8(imgs, np_(Y), np_(T), dec.cfg.grid, os.path.join(out, "fig8_dino.png"))
        else:                                                                 # CeDiRNet: maps, target vs head(T)
            figure9(imgs, np_(Y), np_(dec.target_loss(T, Y, V)[1]), os.path.join(out, "fig9_cedirnet.png"))
    return rows


def ensure_toy_dataset(args, out):
    """Without --data: a small toy dataset generated once in `out` under data_cache/ (data.py generate)."""
    if args.data:
        return
    if os.environ.get("RANK") is not None:
        raise ValueError("under torchrun pass --data DIR (the ranks cannot share a dataset generated on the fly)")
    import data
    if not os.path.isfile(os.path.join(out, "index.json")):
        print(f"generating a tiny toy dataset for {args.task} in {out} (once)")
        if data.main(["generate", "--task", args.task, "--preset", "tiny", "--out", out, "--episodes",
                      str(args.toy_episodes), "--no-progress"]):
            raise ValueError(f"generating the toy dataset in {out} failed (see data.py's message above)")


# ---- Main: train.py's implicit stage 1, then the report ----

def build_argparser():
    ap = argparse.ArgumentParser(description="Distil visual-thought decoders from a frozen X-VLA (§7.2, §8.2).")
    ap.add_argument("--teacher", default="oracle-cedirnet", help=f"one or more of {TEACHERS}, comma-separated (Eq. 25)")
    ap.add_argument("--lambdas", default="", help="Eq. 25 weights as name=value,... (names dino, cedirnet); default 1")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "thesis"], help="tiny: CPU toy world; thesis: §7.2")
    ap.add_argument("--init", default=None, help="X-VLA checkpoint folder to freeze (train.py output or hub folder)")
    ap.add_argument("--data", default=None, help="dataset folder (toy or LeRobot); default: generate a tiny toy one")
    ap.add_argument("--task", default="cloth-corner-fold", help="toy task when --data is not given")
    ap.add_argument("--toy-episodes", type=int, default=6, help="episodes of the generated toy dataset")
    ap.add_argument("--out", required=True, help="output run folder (new or empty, or this run's with --resume)")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out exactly (train.py's resume)")
    ap.add_argument("--force", action="store_true", help="write into a non-empty --out that is not this run's")
    ap.add_argument("--dino-weights", default=None, help="dinov2_vitb14_pretrain.pth for --teacher dino")
    ap.add_argument("--cedirnet-maps", default=None, help="folder of real CeDiRNet maps for --teacher cedirnet")
    ap.add_argument("--teacher-cache", default=None, help="folder to keep teacher outputs across runs (.npy)")
    ap.add_argument("--teacher-device", default=None, help="device of the DINOv2 teacher (default: --device)")
    ap.add_argument("--num-classes", type=int, default=None, help="oracle-dino: classes of its projection (sim.py's)")
    ap.add_argument("--tokenizer", default=None, help="BART tokenizer folder (default: the --init folder)")
    for flag, typ, why in (("steps", int, "optimizer steps"), ("batch-size", int, "the GLOBAL batch size"),
                           ("lr", float, "learning rate"), ("val-every", int, "validation interval"),
                           ("log-every", int, "train-log interval (steps)"), ("val-batches", int, "batches per "
                           "validation"), ("seed", int, "seed (also of a random-init backbone)")):
        ap.add_argument(f"--{flag}", type=typ, default=None, help=f"override train.py's implicit/1 {why}")
    ap.add_argument("--num-workers", type=int, default=0, help="DataLoader workers (0: in the main process)")
    ap.add_argument("--device", default=None, help="default: cuda when available, else cpu")
    ap.add_argument("--cache-z", type=int, default=None,
                    help="1: keep each frame's Z in memory (frozen backbone, so exact); default on for tiny only")
    ap.add_argument("--fig-rows", type=int, default=4, help="frames in the Figure 8/9 PNGs")
    return ap


def stage1_args(args):
    """distill.py's flags, checked, as train.py's implicit stage 1 -> (train.py's parsed and checked args, teachers)."""
    teachers = [t.strip() for t in args.teacher.split(",") if t.strip()]
    if not teachers or set(teachers) - set(TEACHERS):
        raise ValueError(f"--teacher {args.teacher!r}: unknown {sorted(set(teachers) - set(TEACHERS))}; choose from "
                         f"{', '.join(TEACHERS)}")
    names = {t: "dino" if t.endswith("dino") else "cedirnet" for t in teachers}
    if len(set(names.values())) < len(teachers):
        raise ValueError("--teacher: give one DINO-style and/or one CeDiRNet-style teacher, not both of a kind")
    for t, flag, what in (("cedirnet", "--cedirnet-maps", "DIR, one CeDiRNet map per frame"),
                          ("dino", "--dino-weights", "dinov2_vitb14_pretrain.pth")):
        if t in teachers and getattr(args, flag[2:].replace("-", "_")) is None:
            raise ValueError(f"--teacher {t} needs {flag} {what}; --teacher oracle-{t} is the toy world's oracle")
    if args.init is None and args.preset != "tiny":
        raise ValueError("--preset thesis distils from a trained X-VLA: pass --init CHECKPOINT_DIR (e.g. the task "
                         "baseline written by train.py)")
    for flag in ("fig_rows", "toy_episodes"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} {getattr(args, flag)}: must be an integer >= 1")
    if args.init is None and not args.resume:
        print("WARNING: no --init given: distilling from a tiny RANDOM-INIT X-VLA (a teaching run; pass --init for "
              "a trained backbone)", file=sys.stderr)
    root = args.data or os.path.join("data_cache", f"distill_{args.task}_tiny")
    targv = ["--regime", "implicit", "--stage", "1", "--guide", "+".join(names[t] for t in teachers),
             "--init", args.init or "scratch", "--data", root, "--out", args.out,
             "--preset", args.preset, "--num-workers", str(args.num_workers), "--lambdas", args.lambdas]
    for flag in ("steps", "batch_size", "lr", "val_every", "log_every", "val_batches", "seed", "num_classes",
                 "device", "tokenizer", "teacher_cache", "teacher_device"):
        if getattr(args, flag) is not None:
            targv += [f"--{flag.replace('_', '-')}", str(getattr(args, flag))]
    if args.preset == "tiny" and "dino" in teachers and args.lr is None:
        targv += ["--lr", "1e-3"]             # the real DINOv2 teacher needs the §7.2-size decoder: use its §7.2 lr
    targv += ["--dino-weights", args.dino_weights] if "dino" in teachers else []
    targv += ["--cedirnet-maps", args.cedirnet_maps] if "cedirnet" in teachers else []
    targv += ["--cache-z"] if (args.cache_z if args.cache_z is not None else args.preset == "tiny") else []
    targv += ["--resume"] * args.resume + ["--force"] * args.force
    targs = train.parse_args(targv)
    train.check_args(targs)                                                   # every flag, before any work
    return targs, teachers


def main(argv=None):
    args = build_argparser().parse_args(argv)
    targs, teachers = stage1_args(args)
    ensure_toy_dataset(args, targs.data)
    policy = train.run(targs, config_extra={"distill": {"teachers": teachers, "lambdas": args.lambdas}})
    if int(os.environ.get("RANK", 0)) != 0:
        return None
    return report(targs, policy, {"dino" if t.endswith("dino") else "cedirnet": t for t in teachers}, args.fig_rows)


if __name__ == "__main__":
    from machinery.cli_guard import cli
    sys.exit(cli(main, "distill.py"))                      # one line for an error, 130 on Ctrl-C
