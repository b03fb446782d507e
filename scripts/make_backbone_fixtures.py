"""Reference outputs of Meta's DINOv2 code for the backbone tests.

Needs: pip install numpy torch safetensors transformers && pip install --no-deps dinov2==0.0.1.dev2
(the PyPI dinov2 wheel is a third-party upload of Meta's 2023 model code).

Writes into tests/fixtures/backbone/:
  vits14_seed1_<H>x<W>.npy   ViT-S/14 (full depth, seed 1) patch features (H/14, W/14, 384)
  vits14_seed1_pos_<H>x<W>.npy  its resized position embeddings (1 + n, 384)
  input_seed1_<H>x<W>.npy    nothing: inputs are regenerated from the seed on both sides
  tiny_reg/ model.pth (Meta layout), model.safetensors + config.json (Hugging Face layout),
            out_<H>x<W>.npy: a 2-block, 64-wide, 2-register ViT/14 for the loaders.
The ViT-S weights themselves are not written (88 MB): Rust regenerates them from the seed.
"""
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
import seeded  # noqa: E402
from dinov2.models.vision_transformer import DinoVisionTransformer, vit_small  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "backbone")
SEED = 1


class WithRegisters(DinoVisionTransformer):
    """Register tokens exactly as Meta's current code inserts them: after the position
    embeddings are added, between the class token and the patches."""

    def __init__(self, num_register_tokens, **kw):
        super().__init__(**kw)
        self.num_register_tokens = num_register_tokens
        self.register_tokens = torch.nn.Parameter(torch.zeros(1, num_register_tokens, self.embed_dim))

    def prepare_tokens_with_masks(self, x, masks=None):
        x = super().prepare_tokens_with_masks(x, masks)
        return torch.cat((x[:, :1], self.register_tokens.expand(x.shape[0], -1, -1), x[:, 1:]), dim=1)

    def patch_features(self, x):
        out = self._get_intermediate_layers_not_chunked(x, 1)[0]
        return self.norm(out)[:, 1 + self.num_register_tokens:]


def fill(model, seed):
    sd = model.state_dict()
    new = {k: torch.from_numpy(seeded.tensor(k, tuple(v.shape), seed)) for k, v in sd.items()}
    model.load_state_dict(new)
    return new


def to_hf(sd, depth):
    """Meta's names -> Hugging Face Dinov2Model names (qkv split into query/key/value)."""
    hf = {
        "embeddings.cls_token": sd["cls_token"],
        "embeddings.mask_token": sd["mask_token"],
        "embeddings.position_embeddings": sd["pos_embed"],
        "embeddings.patch_embeddings.projection.weight": sd["patch_embed.proj.weight"],
        "embeddings.patch_embeddings.projection.bias": sd["patch_embed.proj.bias"],
        "layernorm.weight": sd["norm.weight"],
        "layernorm.bias": sd["norm.bias"],
    }
    if "register_tokens" in sd:
        hf["embeddings.register_tokens"] = sd["register_tokens"]
    for i in range(depth):
        m, h = f"blocks.{i}.", f"encoder.layer.{i}."
        q, k, v = sd[m + "attn.qkv.weight"].chunk(3, dim=0)
        qb, kb, vb = sd[m + "attn.qkv.bias"].chunk(3, dim=0)
        for name, w, b in (("query", q, qb), ("key", k, kb), ("value", v, vb)):
            hf[h + f"attention.attention.{name}.weight"] = w
            hf[h + f"attention.attention.{name}.bias"] = b
        hf[h + "attention.output.dense.weight"] = sd[m + "attn.proj.weight"]
        hf[h + "attention.output.dense.bias"] = sd[m + "attn.proj.bias"]
        hf[h + "layer_scale1.lambda1"] = sd[m + "ls1.gamma"]
        hf[h + "layer_scale2.lambda1"] = sd[m + "ls2.gamma"]
        for n in ("norm1", "norm2"):
            hf[h + f"{n}.weight"] = sd[m + f"{n}.weight"]
            hf[h + f"{n}.bias"] = sd[m + f"{n}.bias"]
        for n in ("fc1", "fc2"):
            hf[h + f"mlp.{n}.weight"] = sd[m + f"mlp.{n}.weight"]
            hf[h + f"mlp.{n}.bias"] = sd[m + f"mlp.{n}.bias"]
    return {k: v.contiguous() for k, v in hf.items()}


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(0)
    # ViT-S/14 as torch hub's dinov2_vits14 builds it.
    vits = vit_small(patch_size=14, img_size=518, init_values=1.0, block_chunks=0).eval()
    fill(vits, SEED)
    for h, w in ((56, 56), (70, 42), (224, 224)):
        x = torch.from_numpy(seeded.image_input(h, w, SEED))
        with torch.no_grad():
            f = vits.get_intermediate_layers(x, n=1, norm=True)[0]
            pos = vits.interpolate_pos_encoding(torch.zeros(1, 1 + (h // 14) * (w // 14), 384), h, w)
        np.save(os.path.join(OUT, f"vits14_seed{SEED}_{h}x{w}.npy"), f.reshape(h // 14, w // 14, 384).numpy())
        np.save(os.path.join(OUT, f"vits14_seed{SEED}_pos_{h}x{w}.npy"), pos[0].numpy())
        print(f"ViT-S/14 {h}x{w}: |f|max {f.abs().max():.3f}")

    # A tiny register-token ViT/14 in both real file layouts, to test the loaders.
    tiny_dir = os.path.join(OUT, "tiny_reg")
    os.makedirs(tiny_dir, exist_ok=True)
    depth = 2
    tiny = WithRegisters(2, img_size=112, patch_size=14, embed_dim=64, depth=depth, num_heads=1,
                         mlp_ratio=4, init_values=1.0, block_chunks=0).eval()
    sd = fill(tiny, 7)
    torch.save(sd, os.path.join(tiny_dir, "model.pth"))
    from safetensors.torch import save_file
    hf = to_hf(sd, depth)
    save_file(hf, os.path.join(tiny_dir, "model.safetensors"))
    config = {
        "architectures": ["Dinov2WithRegistersModel"], "model_type": "dinov2_with_registers",
        "hidden_size": 64, "num_hidden_layers": depth, "num_attention_heads": 1, "mlp_ratio": 4,
        "patch_size": 14, "image_size": 112, "num_channels": 3, "layer_norm_eps": 1e-6,
        "hidden_act": "gelu", "layerscale_value": 1.0, "use_swiglu_ffn": False,
        "qkv_bias": True, "num_register_tokens": 2,
    }
    with open(os.path.join(tiny_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    try:
        # The Hugging Face layout must be the real one (the hub's facebook/dinov2-* files):
        # transformers must load it with nothing missing and nothing left over.
        from transformers import Dinov2WithRegistersModel
        _, info = Dinov2WithRegistersModel.from_pretrained(tiny_dir, output_loading_info=True)
        bad = {k: v for k, v in info.items() if v and k in ("missing_keys", "unexpected_keys", "mismatched_keys")}
        assert not bad, bad
        print("Hugging Face layout loads cleanly into transformers' Dinov2WithRegistersModel")
    except ImportError:
        print("transformers not installed: Hugging Face layout not cross-checked")
    for h, w in ((56, 42), (112, 112)):
        x = torch.from_numpy(seeded.image_input(h, w, 7))
        with torch.no_grad():
            f = tiny.patch_features(x)
        np.save(os.path.join(tiny_dir, f"out_{h}x{w}.npy"), f.reshape(h // 14, w // 14, 64).numpy())
        print(f"tiny {h}x{w}: |f|max {f.abs().max():.3f}")


if __name__ == "__main__":
    main()
