"""experiments/bench_plan.py -- how fast plan.py plans one action (Algorithm 1, Sec. 2.5) and where
the time goes.

    python -m experiments.bench_plan --paper --threads 1      # CEM 5 x 1000, the first 2 blocks of bridge/0

It builds the first --actions blocks of one goal with --method (Ours by default) and the CEM
settings given, and prints one line

    bench_plan METHOD SEARCH CEM IxM  A s/action  cpu B s/action  (K actions)
      wall: render ..% (.. ms/sample), percept ..%, ...
      cpu:  render ..% (.. ms/sample), percept ..%, ...

from plan.py's timers (wall-clock; B is the process's CPU time, which a busy machine does not
inflate).  A second line times line 6 alone (``observe.SegmentRenderer`` on the same
number of random actions) in ms per sample.  The measured figures are in results/NOTES.md.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch

import data
import util
import plan
import train
from observe import SegmentProcess, SegmentRenderer


@dataclass
class BenchPlanConfig(plan.PlanConfig):
    """Time the planning of a few actions."""
    goals: str = "goals/bridge"
    "the goal set; goal 0 (after --first) is built"
    actions: int = 2
    "build only the first this many blocks of the goal (each is one planned action)"
    render_samples: int = 1000
    "random actions to time line 6 on by itself (0 = skip)"


def bench(cfg: BenchPlanConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    goal = data.load_goals(cfg.goals)[cfg.first]
    goal = {**goal, "blocks": goal["blocks"][:cfg.actions], "masks": goal["masks"][:cfg.actions]}
    oracle = cfg.method in plan.ORACLES
    learned = None if oracle else plan.Learned(train.load_model(cfg.checkpoint, cfg.device), cfg.method == "ours",
                                               cfg.device, cfg.batch, cfg.precision)
    renderer = None if oracle else SegmentProcess() if cfg.render_process else SegmentRenderer()
    ep = plan.Episode(cfg.method, goal, cfg, np.random.default_rng([cfg.seed, cfg.first]), learned, renderer)
    plan.TIMERS.clear()
    t0, c0 = time.perf_counter(), time.process_time()
    steps = ep.run()
    sec, cpu = (time.perf_counter() - t0) / len(steps), (time.process_time() - c0) / len(steps)
    iters, samples = (cfg.oracle_iters, cfg.oracle_samples) if oracle else (cfg.iters, cfg.samples)
    print(f"bench_plan {cfg.method} {getattr(cfg, 'search', 'cem')} CEM {iters}x{samples}  {sec:.2f} s/action  "
          f"cpu {cpu:.2f} s/action  ({len(steps)} actions)\n  wall: {plan.TIMERS.share()}\n"
          f"  cpu:  {plan.TIMERS.share(cpu=True)}", flush=True)
    out = dict(seconds_per_action=sec, cpu_seconds_per_action=cpu, time_share=dict(plan.TIMERS),
               cpu_share=dict(plan.TIMERS.cpu), samples=dict(plan.TIMERS.n))
    if renderer is not None and cfg.render_samples:
        A = plan.ActionDist(*plan.action_ranges()).sample(np.random.default_rng(1), cfg.render_samples)
        t0, c0 = time.perf_counter(), time.process_time()
        renderer(A)
        ms, cpu_ms = 1e3 * (time.perf_counter() - t0) / len(A), 1e3 * (time.process_time() - c0) / len(A)
        print(f"bench_plan line 6 alone: {ms:.3f} ms/sample  cpu {cpu_ms:.3f} ms/sample ({len(A)} random actions)",
              flush=True)
        out["render_ms_per_sample"] = ms
    if renderer is not None:
        renderer.close()
    return out


def main(argv=None):
    cfg = util.cli(BenchPlanConfig, plan.PRESETS, argv, description=__doc__.split("\n")[0])
    plan.check_config(cfg)
    if not 1 <= cfg.actions:
        raise util.UserError(f"--actions must be at least 1, got {cfg.actions}")
    bench(replace(cfg, limit=1))


if __name__ == "__main__":
    util.main_guard(main)
