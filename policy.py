"""policy.py -- a trained policy as one module: X-VLA + visual-thought decoders + fusion (thesis §4-§6, Eq. 24-40).

A library between fusion.py and train.py (it runs inside `python train.py ...` and `python eval.py sim --ckpt DIR`),
so eval.py and bench.py run trained policies without importing the trainer. An action chunk: load_policy ->
Policy.generate_actions -> model.XVLA.sample_actions (the one sampler), through fusion.py's guided transformer
when the checkpoint has a fusion module. Also Teachers (the expert targets of Eq. 24) and evaluate (held-out
losses, Tables 2, 11, 12). Checkpoints: X-VLA under `model.`, decoders under `decoder.<name>.`, fusion under
`fusion.` (docs/conventions.md). Bare "§x.y" / "Eq. n" are the thesis's; "facts X3" is a section of docs/facts.md.
"""
import contextlib
import functools
import itertools
import os

import numpy as np
import torch
import torch.nn as nn

from machinery.checkpoints import load_checkpoint
from machinery.hub import load_hub_state_dict, load_module
from machinery.images import IMAGENET_MEAN, IMAGENET_STD
from machinery.tokenizers import BartTokenizer, WordTokenizer
from model import XVLA, XVLAConfig, flow_matching_loss
from decoder import VisualThoughtDecoder, DecoderConfig
from fusion import GuidanceFusion, FusionConfig, guided_forward
import experts
from machinery.teacher_files import CeDiRNetMapFolder, TeacherCache
from machinery.study_controls import CONTROLS, control_guidance

ACT_TERMS = ("position_loss", "rotate6D_loss", "gripper_loss")            # L_act = their sum (Eq. 5, facts X4)


class Policy(nn.Module):
    """X-VLA, decoders (name -> VisualThoughtDecoder), fusion (or None) in one module, so DDP sees one forward.
    `parts` train, the rest is frozen; the tokens T of `guide_source` are the guidance G (§5.3: the CeDiRNet grid)."""

    def __init__(self, xvla, decoders=None, fusion=None, guide_source=None, parts=("vlm", "transformer"),
                 use_act=True, detach_guidance=False, cache_z=False):
        super().__init__()
        self.xvla = xvla                                     # registration order = parameter order (grad-norm sum)
        self.decoders = decoders if decoders is not None else nn.ModuleDict()
        self.fusion, self.guide_source = fusion, guide_source
        self.parts, self.use_act, self.detach_guidance = set(parts), use_act, detach_guidance
        self.z_cache = {} if cache_z else None              # frozen VLM only: Z and U per (episode, frame)
        self.vision_dropout = 0.0                           # train.py sets TrainConfig.vision_dropout
        for name, mod in self.part_modules().items():
            mod.requires_grad_(name in self.parts)

    def train(self, mode=True):
        """Frozen parts stay in eval mode (no dropout / drop-path: a frozen VLM's Z is deterministic; our choice)."""
        super().train(mode)
        for name, mod in self.part_modules().items():
            mod.train(mode and name in self.parts)
        return self

    def part_modules(self):
        """vlm, transformer, decoder (when there is one), fusion (when there is one)."""
        d = dict(vlm=self.xvla.vlm, transformer=self.xvla.transformer, decoder=self.decoders, fusion=self.fusion)
        return {k: m for k, m in d.items() if m is not None and (k != "decoder" or len(m))}

    def transformer_fn(self, guidance=None):                                  # X-VLA's signature; native for None
        return functools.partial(guided_forward, self.xvla.transformer, self.fusion, guidance=guidance)

    def vlm(self, batch):
        """forward_vlm, no graph when frozen; cache_z: a frozen VLM's Z, U once per frame (exact: no augmentation)."""
        if self.z_cache is None or "vlm" in self.parts:
            with torch.set_grad_enabled(torch.is_grad_enabled() and "vlm" in self.parts):
                return self.xvla.forward_vlm(batch["input_ids"], batch["images"], batch["image_mask"])
        keys = list(zip(batch["episode_index"].tolist(), batch["frame_index"].tolist()))
        if not all(k in self.z_cache for k in keys):
            with torch.no_grad():
                out = self.xvla.forward_vlm(batch["input_ids"], batch["images"], batch["image_mask"])
            self.z_cache.update({k: (out["vlm_features"][i], out["aux_visual_inputs"][i]) for i, k in enumerate(keys)})
        Z, U = (torch.stack(v) for v in zip(*(self.z_cache[k] for k in keys)))
        return {"vlm_features": Z, "aux_visual_inputs": U}                    # (B, N_z, D), (B, N_u, D)

    def encode(self, batch, need_guide):
        vlm, tokens = self.vlm(batch), {}
        for name, dec in self.decoders.items():
            if need_guide or (self.fusion is not None and name == self.guide_source):
                with torch.set_grad_enabled(torch.is_grad_enabled() and "decoder" in self.parts):
                    tokens[name] = dec(vlm["vlm_features"])                   # (B, M, D_T)  Eq. 17
        return vlm, tokens

    def guidance(self, tokens, batch):
        if self.fusion is None:
            return None                                                       # native X-VLA
        if self.guide_source in CONTROLS:             # the study's positive / negative controls, not the method
            cfg = self.fusion.cfg
            return control_guidance(self.guide_source, batch, cfg.n_guide, cfg.d_guide)
        G = tokens[self.guide_source]                                         # (B, M_g, D_g)  Eq. 28
        return G.detach() if self.detach_guidance else G

    def forward(self, batch, t, eps, targets=None):
        """guide_<name> = D_k (Eq. 24-27) per target (Y, valid); L_act's terms (Eq. 5; guided: Eq. 40) if use_act."""
        targets = targets or {}
        vlm, tokens = self.encode(batch, need_guide=bool(targets))
        out = {f"guide_{name}": self.decoders[name].target_loss(tokens[name], Y, V)[0]
               for name, (Y, V) in targets.items()}
        if self.use_act:
            if self.training and self.vision_dropout > 0:   # ours, not the thesis: these samples see the scene via G
                keep = (batch["vision_u"] >= self.vision_dropout).to(batch["proprio"])   # (B,) train.py: dropout_noise
                vlm = {k: v * keep.view(-1, *[1] * (v.dim() - 1)) for k, v in vlm.items()}    # decoders saw all Z
            denoise = self.xvla.denoiser(vlm, batch["domain_id"], batch["proprio"],
                                         self.transformer_fn(self.guidance(tokens, batch)))
            fm = flow_matching_loss(denoise, batch["action"], t=t, eps=eps, form=self.xvla.cfg.flow_form)
            out.update({k: fm[k] for k in ACT_TERMS})
        return out

    @torch.no_grad()
    def generate_actions(self, batch, steps=None, eps=None):
        """(B, C, 20), sigmoid on the gripper dims: X-VLA's sampler through the (guided) transformer."""
        vlm, tokens = self.encode(batch, need_guide=False)                    # the VLM and decoder run once
        return self.xvla.sample_actions(vlm, batch["domain_id"], batch["proprio"], steps=steps, eps=eps,
                                        transformer=self.transformer_fn(self.guidance(tokens, batch)))

    def checkpoint_tensors(self):
        """X-VLA in the hub layout under `model.`, then `decoder.<name>.` and `fusion.` (docs/conventions.md)."""
        t = dict(self.xvla.hub_state_dict())
        for name, dec in self.decoders.items():
            t.update({f"decoder.{name}.{k}": v for k, v in dec.state_dict().items()})
        if self.fusion is not None:
            t.update({f"fusion.{k}": v for k, v in self.fusion.state_dict().items()})
        return {k: v.detach().contiguous().cpu() for k, v in t.items()}


# ---- Building and loading ----

def model_config(config, preset="tiny"):
    """config.json dict -> XVLAConfig through model's one dispatch (XVLAConfig.from_json: ours, LeRobot's, the
    parity fixture's); None (scratch) -> the preset's; a folder whose config names no architecture (e.g. a bare hub
    download) -> lerobot/xvla-base's numbers."""
    if config is None:
        return XVLAConfig.preset("full" if preset == "thesis" else "tiny")
    if not isinstance(config, dict) or not ({"model", "type", "vision"} & set(config)):
        return XVLAConfig.preset("full")
    return XVLAConfig.from_json(config)


def load_prefixed(module, tensors, prefix, source):
    sd = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    if not sd:
        raise KeyError(f"{source} has no tensors under {prefix!r}")
    load_module(module, sd, source, prefix)                   # strict, each tensor of the parameter's dtype kind


def build_policy(init, device="cpu", *, preset="tiny", decoders="kept", guide=("cedirnet",), full_dino=False,
                 fusion_mode=None, layers=None, guide_source="cedirnet", parts=("vlm", "transformer"), use_act=True,
                 detach_guidance=False, cache_z=False, source="--init"):
    """init: None (scratch) or (tensors, config). decoders: "none" | "new" (one per `guide` name, or the saved one of
    that name) | "need" (the checkpoint's, required) | "kept" (the checkpoint's, if any). fusion_mode: P_g, gates."""
    tensors, icfg = init if init is not None else ({}, None)   # non-finite weights: refused by load_checkpoint
    from machinery.checks import check_run_config              # the rest of config.json: domain id, stats, sections
    mcfg = check_run_config(icfg, model_config(icfg, preset), source, DecoderConfig, FusionConfig)
    xvla = XVLA(mcfg)
    if init is not None:
        load_hub_state_dict(xvla, tensors, strict=True, source=source)
    icfg = icfg or {}
    saved, decs = icfg.get("decoders") or {}, nn.ModuleDict()
    if decoders == "need" and not saved:
        raise ValueError(f"{source} holds no visual-thought decoder; run --regime implicit --stage 1 (or distill.py) "
                         f"first and pass its output as --init")
    for name in (guide if decoders == "new" else saved if decoders in ("need", "kept") else ()):
        full = preset == "thesis" or (name == "dino" and full_dino)          # §7.2 sizes (the real DINOv2's)
        decs[name] = VisualThoughtDecoder(DecoderConfig.from_dict(saved[name]) if name in saved else
                                          DecoderConfig.preset(name if full else f"{name}-tiny", d_z=mcfg.d_model))
        if name in saved:
            load_prefixed(decs[name], tensors, f"decoder.{name}.", source)
    if guide_source not in CONTROLS:
        guide_source = guide_source if guide_source in decs else next(iter(decs), None)
    fusion = None
    if fusion_mode is not None:                                               # G = the guide source's tokens, §5.3
        honest = guide_source if guide_source in decs else "cedirnet" if "cedirnet" in decs else next(iter(decs))
        d = decs[honest].cfg                     # a control takes the honest G's size; default I_sel: §8.3.2
        layers = tuple(layers or ((6, 12, 18) if mcfg.depth == 24 else sorted({mcfg.depth // 4, 3 * mcfg.depth // 4})))
        fcfg = FusionConfig(mode=fusion_mode, d_guide=d.d_t, hidden=mcfg.hidden, n_guide=d.num_queries, layers=layers)
        fusion = GuidanceFusion(fcfg)
        old = icfg.get("fusion")
        if old and old.get("mode") == fusion_mode and any(k.startswith("fusion.") for k in tensors):
            if FusionConfig.from_dict(old) != fcfg:
                raise ValueError(f"{source} has fusion {old}, this run asks for {fcfg.to_dict()}; drop --layers or "
                                 f"start from the implicit checkpoint")
            load_prefixed(fusion, tensors, "fusion.", source)                 # continue an explicit run
    return Policy(xvla, decs, fusion, guide_source, parts=parts, use_act=use_act, detach_guidance=detach_guidance,
                  cache_z=cache_z).to(device), mcfg


def load_policy(path, device="cpu"):
    """A checkpoint folder written by train.py -> (Policy in eval mode, config dict). For eval.py / bench.py."""
    tensors, config, _ = load_checkpoint(path, with_train_state=False, config_check=XVLAConfig.from_json)
    fus = config["fusion"] if isinstance(config.get("fusion"), dict) else {}   # else build_policy names it
    policy, _ = build_policy((tensors, config), torch.device(device), fusion_mode=fus.get("mode"),
                             layers=fus.get("layers"), guide_source=config.get("guide_source"), source=path)
    return policy.eval(), config


def make_tokenizer(mcfg, folder=None):
    """The one tokenizer factory: BART's when `folder` holds its files, else WordTokenizer (it fits the tiny model)."""
    if folder and any(os.path.exists(os.path.join(folder, f)) for f in ("tokenizer.json", "vocab.json")):
        return BartTokenizer.from_folder(folder)
    if mcfg.vocab_size >= 50000:
        raise FileNotFoundError("the full model needs the BART tokenizer files: pass --tokenizer DIR holding "
                                "vocab.json + merges.txt (or tokenizer.json) of lerobot/xvla-base")
    return WordTokenizer()


# ---- Teachers: the expert targets Y* of Eq. 24 (toy-world oracles by default, the real experts on request) ----

def to_uint8(images):
    """The one inverse of the ImageNet normalisation: (B, 3, S, S) -> uint8 (B, S, S, 3)."""
    mean, std = (torch.tensor(c).view(1, 3, 1, 1) for c in (IMAGENET_MEAN, IMAGENET_STD))
    x = (images.detach().float().cpu() * std + mean).clamp(0, 1)
    return (x * 255).round().to(torch.uint8).permute(0, 2, 3, 1)


def oracle_classes(config):
    """Class count of the toy DINO oracle's projection: the decoder's distillation's, else sim.py's label count."""
    import sim
    return int(config.get("oracle_num_classes") or (config.get("distill") or {}).get("num_classes") or len(sim.SEG))


class Teachers:
    """name -> (Y, valid or None) per decoder for a CPU batch, each frame computed once (memory; cache_dir: disk).
    cedirnet: CeDiRNet maps (cedirnet_maps, dense), else the toy ORACLE's direction field toward the annotated
    corners; dino: DINOv2 ViT-B/14 (dino_weights), else the toy ORACLE (segmentation class histograms, projected)."""

    def __init__(self, decoders, dino_weights=None, cedirnet_maps=None, num_classes=None, device="cpu",
                 cache_dir=None, memory=True):
        if num_classes is None:                  # the oracle's classes default to the toy world's appearance labels
            import sim
            num_classes = len(sim.SEG)
        self.decoders, self.num_classes = decoders, num_classes
        self.dino = experts.DinoV2Teacher(dino_weights, device=device) if dino_weights and "dino" in decoders else None
        self.maps = CeDiRNetMapFolder(cedirnet_maps) if cedirnet_maps else None
        self.cache = TeacherCache(cache_dir, memory=memory)

    def __call__(self, batch, device):
        ep, fr = batch["episode_index"].tolist(), batch["frame_index"].tolist()
        keys = [f"ep{e:06d}_fr{f:06d}" for e, f in zip(ep, fr)]
        get, out = self.cache.get, {}
        for name, dec in self.decoders.items():
            V = None
            if dec.head is not None and self.maps is not None:               # real CeDiRNet maps (Eq. 27)
                Y = [get("cedmap_" + k, self.maps, ep[i], fr[i]) for i, k in enumerate(keys)]
            elif dec.head is not None:                                        # oracle direction field
                need(batch, "corners_px", "the CeDiRNet guide", "--cedirnet-maps DIR")
                H, W = (batch["segmentation"] if "segmentation" in batch else batch["images"]).shape[-2:]
                fn, C = experts.oracle_direction_targets, batch["corners_px"]
                pairs = [get("ced_" + k, fn, C[i].numpy(), int(H), int(W)) for i, k in enumerate(keys)]
                Y, V = [p[0] for p in pairs], torch.stack([torch.as_tensor(p[1]) for p in pairs]).to(device)
            elif self.dino is not None:                                       # real DINOv2 (Eq. 26)
                Y = [self.cache.peek("dinov2_" + k) for k in keys]
                todo = [i for i, v in enumerate(Y) if v is None]
                if todo:                                                      # one batched forward
                    for i, E in zip(todo, self.dino(to_uint8(batch["images"][todo, 0]))):
                        Y[i] = self.cache.put("dinov2_" + keys[i], E)
            else:                                                             # oracle semantic features
                need(batch, "segmentation", "the DINOv2 guide", "--dino-weights PATH")
                Y = [get("dino_" + k, experts.oracle_semantic_patch_features, batch["segmentation"][i].numpy(),
                         tuple(dec.cfg.grid), self.num_classes, dec.cfg.d_t) for i, k in enumerate(keys)]
            out[name] = (torch.stack([torch.as_tensor(np.asarray(y)) for y in Y]).to(device), V)
        return out


def need(batch, key, what, real):
    if key not in batch:
        raise ValueError(f"{what} needs {real} (the real teacher) or a toy dataset with {key} annotations")


# ---- Batches and held-out evaluation ----

def to_device(batch, device, domain_id):
    """Refuse non-finite inputs (naming the field and frame), then move to `device` with the SO-101 prompt row."""
    for k in [k for k in ("images", "proprio", "action") if k in batch]:     # what enters the model
        bad = ~torch.isfinite(batch[k].reshape(len(batch[k]), -1)).all(1)      # (B,) per sample, on the CPU
        if bool(bad.any()):
            i = int(bad.nonzero()[0])
            raise ValueError(f"batch field {k!r} holds NaN/inf at episode {int(batch['episode_index'][i])} frame "
                                 f"{int(batch['frame_index'][i])}; fix or drop that frame of the dataset")
    out = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
    out["domain_id"] = torch.full_like(out["domain_id"], domain_id)
    return out


def flow_noise(seed, step, micro, positions, global_batch, chunk, dim, device):
    """(t, eps) for the samples at `positions` of one global micro-batch, drawn for the whole global batch from a
    generator seeded by (seed, step, micro): every rank and a resumed run see the same noise for the same sample
    position. t is X-VLA's stratified draw over the global batch (facts X3)."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step) * 1009 + int(micro))
    u = torch.rand(1, generator=g)
    t = (u + torch.arange(global_batch) / global_batch) % (1 - 1e-5)          # (B_global,)
    eps = torch.randn(global_batch, chunk, dim, generator=g)                  # (B_global, C, 20)
    return t[positions].to(device), eps[positions].to(device)


@torch.no_grad()
def evaluate(policy, loader, teachers, device, domain_id, max_batches, seed, autocast=contextlib.nullcontext):
    """Mean of each loss over the first max_batches batches, fixed noise per batch (comparable across runs)."""
    was, sums, n, cfg = policy.training, {}, 0, policy.xvla.cfg
    policy.eval()
    for i, batch in enumerate(itertools.islice(loader, max_batches)):
        targets = teachers(batch, device) if teachers is not None else {}
        batch = to_device(batch, device, domain_id)
        B = batch["action"].shape[0]
        t, eps = flow_noise(seed + 7, 10 ** 6, i, torch.arange(B), B, cfg.chunk, cfg.action_dim, device)
        with autocast():
            out = policy(batch, t, eps, targets)
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v) * B
        n += B
    policy.train(was)
    res = {k: v / max(n, 1) for k, v in sums.items()}
    return dict(res, act=sum(res.get(k, 0.0) for k in ACT_TERMS), samples=n)

