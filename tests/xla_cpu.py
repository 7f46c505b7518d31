"""XLA settings for the few test programs whose run time, not their compile time, dominates.

conftest.py compiles every program at --xla_backend_optimization_level=0 without LLVM's expensive
passes: most of the suite's programs run for milliseconds, and LLVM's optimisation passes would cost
more than they save. A few programs run for long enough that level 0's slower code dominates
instead; `jit_long_running` jits those at level 1 without LLVM's expensive passes, and library
functions that jit their own programs take the same settings as `compiler_options=LONG_RUNNING`
(`cac_jax.evaluate`). Measured on the 2-core CPU with the suite's XLA flags (loop emitters),
2026-12-16 (the last row 2026-12-17), compile + run:

  program                                     level 0            level 1
  CQL bandit, 4 seeds x 3000 updates          5.7 s + 116 s      6.9 s + 29 s
  MJX hopper rollout, 3 x 2 episodes x 100    73 s (then 5.4 s)  82 s (then 1.4 s)
  MJX hopper reset_to + step, 100 states      33-43 s + 0.5 s    55-60 s + 0.5 s
  the same, one state, called 100 times       32-41 s + 1.5 s    36-41 s + 1.0 s

so the training loops and the evaluation rollouts use LONG_RUNNING, and test_envs.py's MJX programs
(one step from each of 100 states, one state per call; 65 steps of 4 hoppers) do not.

The numbers a test checks are computed within one compiled program, so the level changes how fast
they come, not whether they pass.
"""
from __future__ import annotations

import jax

LONG_RUNNING = {"xla_backend_optimization_level": 1, "xla_llvm_disable_expensive_passes": True}


def jit_long_running(fun, **jit_kwargs):
    """`jax.jit(fun, **jit_kwargs)` compiled with the LONG_RUNNING settings."""
    return jax.jit(fun, compiler_options=LONG_RUNNING, **jit_kwargs)

