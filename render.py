"""render.py -- the rendering engine of O2P2, Section 2.3 (sizes from the appendix).

    python render.py        # prints the decoder's feature-map sizes: 1 -> 5 -> 13 -> 30 -> 64

Two convolutional decoders map each object vector o_k (as a 1 x 1 map) to an image A_k and a
one-channel heatmap H_k: transposed convolutions with {128, 64, 32, 3 (or 1)} channels, kernels
{5, 5, 6, 6}, stride 2, so 1 -> 5 -> 13 -> 30 -> 64 pixels exactly.  The composite is a per-pixel
weighted average of the object images whose weights come from the *negated* heatmaps (lower means
nearer, like a depth pass):

    w_k(p) = exp(-H_k(p)) / sum_j exp(-H_j(p))          (softmax over the valid objects j)
    I_hat(p) = sum_k w_k(p) A_k(p)

Padded objects get H = +inf, i.e. weight 0: they are invisible.  There is no background model;
every object image learns to carry the floor and sky around its block.  A_k passes through a
sigmoid so images lie in [0, 1] (the paper does not say which output non-linearity it used).
All valid objects of the batch go through each decoder in one call; padded slots are never decoded.

Letters: B scenes, N objects (padded), D object size, H = W = 64 pixels.
"""
from __future__ import annotations

import torch
from torch import nn


def decoder(D: int, width: int, out: int) -> nn.Sequential:
    c = [D, 4 * width, 2 * width, width]  # paper: D -> 128, 64, 32 -> out
    return nn.Sequential(
        nn.ConvTranspose2d(c[0], c[1], 5, 2), nn.ReLU(inplace=True),  # 1 -> 5
        nn.ConvTranspose2d(c[1], c[2], 5, 2), nn.ReLU(inplace=True),  # 5 -> 13
        nn.ConvTranspose2d(c[2], c[3], 6, 2), nn.ReLU(inplace=True),  # 13 -> 30
        nn.ConvTranspose2d(c[3], out, 6, 2))  # 30 -> 64


def composite(A: torch.Tensor, H: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """I_hat = sum_k softmax_k(-H_k) A_k.  A (B, N, 3, h, w), H (B, N, 1, h, w) -> (B, 3, h, w).

    Where one object's heatmap is far below the others', the composite is that object's image:

    >>> A = torch.stack([torch.zeros(3, 2, 2), torch.ones(3, 2, 2)])[None]   # object 0 black, 1 white
    >>> H = torch.zeros(1, 2, 1, 2, 2); H[0, 1, 0, 0, 0] = -50.0              # object 1 nearest at (0, 0)
    >>> composite(A, H)[0, 0].tolist()
    [[1.0, 0.5], [0.5, 0.5]]

    A padded object is invisible whatever its heatmap says:

    >>> composite(A, H, valid=torch.tensor([[True, False]]))[0, 0].tolist()
    [[0.0, 0.0], [0.0, 0.0]]

    whatever its image holds, inf included:

    >>> composite(A.masked_fill(A > 0.5, float("inf")), H, valid=torch.tensor([[True, False]]))[0, 0].tolist()
    [[0.0, 0.0], [0.0, 0.0]]
    """
    if valid is not None:
        pad = ~valid[:, :, None, None, None]  # (B, N, 1, 1, 1)
        H = H.masked_fill(pad, float("inf"))  # padded: weight 0
        A = A.masked_fill(pad, 0.0)  # and no value: 0 * inf would be nan
    w = torch.softmax(-H, dim=1)  # (B, N, 1, h, w): w_k = exp(-H_k) / sum_j exp(-H_j)
    return (w * A).sum(1)  # (B, 3, h, w): I_hat(p) = sum_k w_k(p) A_k(p)


class Renderer(nn.Module):
    """f_render: O (B, N, D) -> I_hat (B, 3, 64, 64), object images A (B, N, 3, 64, 64),
    heatmaps H (B, N, 1, 64, 64).

    >>> f_render = Renderer(D=8, width=4)
    >>> [tuple(t.shape) for t in f_render(torch.zeros(2, 3, 8))]
    [(2, 3, 64, 64), (2, 3, 3, 64, 64), (2, 3, 1, 64, 64)]
    """

    def __init__(self, D: int = 256, width: int = 32):
        super().__init__()
        self.image = decoder(D, width, 3)
        self.heatmap = decoder(D, width, 1)

    def forward(self, O: torch.Tensor, valid: torch.Tensor | None = None):
        B, N, D = O.shape
        if valid is None:
            valid = torch.ones(B, N, dtype=torch.bool, device=O.device)
        z = O[valid].reshape(-1, D, 1, 1)  # (V, D, 1, 1): only the V real objects are decoded (~3.5 of 5 in training)
        A_v = torch.sigmoid(self.image(z))  # (V, 3, 64, 64) = A_k
        H_v = self.heatmap(z).to(A_v.dtype)  # (V, 1, 64, 64) = H_k
        A = A_v.new_zeros(B, N, 3, 64, 64).index_put((valid,), A_v)  # (B, N, 3, 64, 64); padded: black ...
        H = A_v.new_full((B, N, 1, 64, 64), float("inf")).index_put((valid,), H_v)  # ... and H = +inf, invisible
        return composite(A, H), A, H


if __name__ == "__main__":
    f = Renderer()
    x = torch.zeros(1, 256, 1, 1)
    for layer in f.image:
        x = layer(x)
        if isinstance(layer, nn.ConvTranspose2d):
            print(f"{str(layer):75s} -> {tuple(x.shape)}")
    print(f"parameters {sum(p.numel() for p in f.parameters()):,}")
