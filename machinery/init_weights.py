"""Machinery, not the thesis: parameter initialisation before any training. X-VLA's `basic_init` for the action
transformer, and for the Florence-2 / BART side the usual recipe of a fresh start (a pretrained run overwrites it)."""
import torch.nn as nn


def basic_init(transformer):
    """X-VLA `basic_init`: xavier_uniform Linear weights, zero biases; pos_emb and soft prompts N(0, 0.02)."""
    for m in transformer.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
    nn.init.normal_(transformer.pos_emb, std=0.02)
    nn.init.normal_(transformer.soft_prompt_hub.weight, std=0.02)


def fresh_init(vlm):
    """Truncated normal 0.02 for Linear weights and the projection, normal 0.02 for tables (padding row zero), zero
    biases, LayerNorm 1/0 -- the usual BART/DaViT recipe."""
    for m in vlm.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)
            if m.padding_idx is not None:
                nn.init.zeros_(m.weight[m.padding_idx])
    nn.init.trunc_normal_(vlm.image_projection, std=0.02)
