"""Exercise 2 -- the heatmap composite (Sec. 2.3).              check: python -m assignments.check 2

The renderer decodes every object vector o_k into an image A_k and a one-channel heatmap H_k, and
composes the scene as a per-pixel weighted average of the object images.  The weights come from
the *negated* heatmaps, so a lower heatmap means nearer to the camera (like a depth pass):

    w_k(p)   = exp(-H_k(p)) / sum_j exp(-H_j(p))        softmax over the objects j of the scene
    I_hat(p) = sum_k w_k(p) A_k(p)

Scenes are padded to N objects; ``valid`` (B, N) says which are real.  A padded object is
invisible: it gets weight 0 wherever it is and whatever its A and H hold.  ``valid=None`` means
every object is real.  The result must be finite even for large heatmap values (|H| ~ 1000) and
must keep the graph (gradients flow to A and H).  Do not call ``render.composite``.
"""
from __future__ import annotations

import torch


def composite(A: torch.Tensor, H: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """I_hat = sum_k softmax_k(-H_k) A_k.

    A (B, N, 3, h, w) object images, H (B, N, 1, h, w) heatmaps, valid (B, N) bool or None
    -> I_hat (B, 3, h, w).
    """
    # YOUR CODE HERE
    raise NotImplementedError
