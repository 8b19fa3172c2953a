"""Exercise 1 -- the pairwise physics sum (Sec. 2.2).          check: python -m assignments.check 1

The physics module predicts, for every object vector o_k of a scene, the vector o_bar_k of the same
object once physics has run to a steady state:

    o_bar_k = f_trans(o_k) + sum_{j != k} f_interact(o_k, o_j) + o_k                (Sec. 2.2)

f_trans (a unary MLP, D -> D) and f_interact (a binary MLP on the concatenation [o_k, o_j], 2D -> D)
are given: they are ``self.f_trans`` and ``self.f_interact``, built by ``physics.Physics.__init__``.
Your job is ``forward``: the sum, batched over B scenes with a variable number of objects.

Scenes are padded to N objects; ``valid`` (B, N) says which objects are real.  A padded object
takes part in no sum (neither as o_k nor as o_j) and is returned exactly as it came in, so that
whatever a padded slot holds (zeros, leftovers, 1e4, inf) changes neither O_bar nor the gradients
of f_trans and f_interact.  Mind inf: multiplying by a 0/1 mask makes inf * 0 = nan, in the forward
pass and in the backward pass of an MLP that read it; torch.where picks without multiplying.
``valid=None``: every object is real.

Rules: no Python loop over scenes or objects (use broadcasting: ``unsqueeze``/``expand``); keep
the graph (no ``torch.no_grad``, no ``.detach()``); do not call ``physics.Physics.forward``.

The checker compares your forward and its gradients with the reference on random weights, with
and without padding, and tests permutation equivariance: permuting the objects must permute the
prediction.
"""
from __future__ import annotations

import torch

import physics


class Physics(physics.Physics):
    """f_physics: O (B, N, D), valid (B, N) bool or None -> O_bar (B, N, D).

    self.f_trans     (..., D)  -> (..., D)
    self.f_interact  (..., 2D) -> (..., D), its input is torch.cat([o_k, o_j], -1)
    """

    def forward(self, O: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        B, N, D = O.shape
        # YOUR CODE HERE: O_bar (B, N, D); padded objects returned unchanged
        raise NotImplementedError
