"""perceive.py -- the perception module of O2P2, Section 2.1 (sizes from the appendix).

    python perceive.py      # prints the shapes through the encoder at paper size

    O = f_percept(S),   S = {s_k}_{k=1..N},   O = {o_k}_{k=1..N},   o_k = f_percept(s_k)

A four-layer convolutional encoder applied to each segment on its own: conv (kernel 4, stride 2,
padding 1) with {32, 64, 128, 256} channels and ReLU, 64 -> 32 -> 16 -> 8 -> 4 pixels, then one
fully connected layer to the D = 256 object vector.  ``width`` scales the channels (tiny runs use 8).

Input form: a segment s_k is the RGB image *masked to the object*, black elsewhere, 3 channels in
[0, 1] (``segments``).  We use this form rather than an RGB + mask 4-channel input because it is
what the paper calls a segment, and because planning (Algorithm 1, line 6) observes a sampled
action as exactly such an image: the block rendered alone, cut out by its own mask.

Letters used in shape comments: B scenes in a batch, N objects per scene (padded), D object size,
C channels, H = W = 64 pixels.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


def images(img) -> torch.Tensor:
    """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [0, 1]: the model's image layout.

    >>> tuple(images(np.zeros((2, 64, 64, 3), np.uint8)).shape)
    (2, 3, 64, 64)
    """
    return torch.as_tensor(np.asarray(img)).float().div_(255).movedim(-1, -3)


def segments(img, masks) -> torch.Tensor:
    """S: the image masked to each object, as the model's float input.

    img uint8 (..., H, W, 3), masks bool (..., N, H, W) -> float (..., N, 3, H, W) in [0, 1].

    >>> img = np.full((64, 64, 3), 255, np.uint8); m = np.zeros((2, 64, 64), bool); m[0, :2] = True
    >>> S = segments(img, m); tuple(S.shape), float(S[0].sum()), float(S[1].sum())
    ((2, 3, 64, 64), 384.0, 0.0)
    """
    masks = torch.as_tensor(np.asarray(masks))
    return images(img).unsqueeze(-4) * masks.unsqueeze(-3)  # (..., 1, 3, H, W) * (..., N, 1, H, W)


class Perception(nn.Module):
    """f_percept: segments (B, N, 3, 64, 64) -> object vectors O (B, N, D).

    >>> f_percept = Perception(D=16, width=4)
    >>> tuple(f_percept(torch.zeros(2, 5, 3, 64, 64)).shape)
    (2, 5, 16)
    """

    def __init__(self, D: int = 256, width: int = 32):
        super().__init__()
        c = [3, width, 2 * width, 4 * width, 8 * width]  # paper: 3 -> 32, 64, 128, 256
        layers = []
        for i in range(4):
            layers += [nn.Conv2d(c[i], c[i + 1], kernel_size=4, stride=2, padding=1), nn.ReLU(inplace=True)]
        self.conv = nn.Sequential(*layers)  # 64 -> 32 -> 16 -> 8 -> 4
        self.fc = nn.Linear(c[4] * 4 * 4, D)
        self.D = D

    def forward(self, S: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """``valid`` (B, N), when given, says which segments are real: only those are encoded, and the
        padded slots of O are zeros (no module reads them: f_physics and f_render mask them out).

        >>> f_percept = Perception(D=4, width=2); S = torch.rand(1, 3, 3, 64, 64)
        >>> valid = torch.tensor([[True, True, False]])
        >>> O = f_percept(S, valid); torch.allclose(O[:, :2], f_percept(S)[:, :2], atol=1e-6), O[0, 2].abs().sum().item()
        (True, 0.0)
        """
        B, N = S.shape[:2]
        if valid is None:
            valid = torch.ones(B, N, dtype=torch.bool, device=S.device)
        x = self.conv(S[valid])  # (V, 8w, 4, 4): the V real segments, each on its own
        o = self.fc(x.flatten(1))  # (V, D): o_k = f_percept(s_k)
        return o.new_zeros(B, N, self.D).index_put((valid,), o)  # (B, N, D) = O, padded slots 0


if __name__ == "__main__":
    f = Perception()
    x = torch.zeros(1, 1, 3, 64, 64)
    for layer in f.conv:
        x_in = x.flatten(0, 1) if x.dim() == 5 else x
        x = layer(x_in)
        if isinstance(layer, nn.Conv2d):
            print(f"{str(layer):70s} -> {tuple(x.shape)}")
    print(f"fc -> {tuple(f.fc(x.flatten(1)).shape)}   parameters {sum(p.numel() for p in f.parameters()):,}")
