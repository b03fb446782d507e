"""PyTorch reference reconstruction errors of the authors' three STEPP checkpoints.

Needs: pip install numpy torch, and ../shared/weights/stepp-upstream/ (the checkpoints).
Writes tests/fixtures/autoencoder/features.npy (64 seeded 384-dim rows) and
errors_<checkpoint stem>.npy: MSE over the 384 dims between each row and its
reconstruction by ReconstructMLP(384, [256, 128, 64, 32, 64, 128, 256]).
"""
import glob
import os
import sys

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.dirname(__file__))
import seeded  # noqa: E402

HERE = os.path.dirname(__file__)
OUT = os.path.join(HERE, "..", "tests", "fixtures", "autoencoder")
CKPTS = os.path.join(HERE, "..", "..", "shared", "weights", "stepp-upstream")


def reconstruct_mlp(widths):
    layers = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    m = nn.Module()
    m.model = nn.Sequential(*layers)
    return m


def main():
    os.makedirs(OUT, exist_ok=True)
    # DINOv2 patch features after the final LayerNorm are O(1): uniform [-2, 2).
    x = (seeded.uniform("autoencoder features", 5, 64 * 384) * np.float32(2.0)).reshape(64, 384)
    np.save(os.path.join(OUT, "features.npy"), x)
    for path in sorted(glob.glob(os.path.join(CKPTS, "*.pth"))):
        sd = torch.load(path, map_location="cpu", weights_only=True)
        m = reconstruct_mlp([384, 256, 128, 64, 32, 64, 128, 256, 384])
        m.load_state_dict(sd)
        with torch.no_grad():
            t = torch.from_numpy(x)
            err = ((m.model(t) - t) ** 2).mean(dim=1).numpy()
        stem = os.path.basename(path)[:-4]
        np.save(os.path.join(OUT, f"errors_{stem}.npy"), err.astype(np.float32))
        print(stem, err[:4])


if __name__ == "__main__":
    main()
