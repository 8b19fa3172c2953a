"""Exercise 5 -- the tower metric (Sec. 3.2, Table 1).          check: python -m assignments.check 5

A build (the blocks the planner placed, read back from the simulator) is scored against its goal:

  * the error between two blocks is the mean over x, y, z of the squared position difference plus
    the mean over r, g, b of the squared colour difference (orientation is not counted);
  * matching is greedy: each goal block, in goal order, takes the *remaining* built block with the
    smallest error (a built block is matched at most once); a goal block left without a built block
    gets error inf;
  * max_error is the largest error over all goal blocks (so inf when one is left unmatched);
  * a build succeeds when every matched pair has the same shape, the build has as many blocks as
    the goal, and max_error is below the threshold (strictly: max_error < threshold).

Leave the lists you are given as they are (work on copies).

Blocks are ``data.Block(shape, pos, quat, rgb)``: ``shape`` a string in data.SHAPES, ``pos`` (3,),
``rgb`` (3,) in [0, 1], numpy arrays.  No ties need breaking in the checker's builds.
"""
from __future__ import annotations

import numpy as np  # noqa: F401

from data import Block


def block_error(a: Block, b: Block) -> float:
    """mean_xyz (a.pos - b.pos)^2 + mean_rgb (a.rgb - b.rgb)^2."""
    # YOUR CODE HERE
    raise NotImplementedError


def match_blocks(goal: list[Block], built: list[Block]) -> list[dict]:
    """One dict per goal block i, in goal order: dict(goal=i, built=index into the whole ``built``
    list as given, or None, error=float (inf when unmatched), same_shape=bool)."""
    # YOUR CODE HERE
    raise NotImplementedError


def score_build(goal: list[Block], built: list[Block], threshold: float = 0.2) -> dict:
    """dict(success=bool, max_error=float (the largest error over all goal blocks), shapes_ok=bool
    (every pair the same shape and len(built) == len(goal)), matches=match_blocks(goal, built))."""
    # YOUR CODE HERE
    raise NotImplementedError
