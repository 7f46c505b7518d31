"""XLA settings for the few test programs whose run time, not their compile time, dominates.

conftest.py compiles every program at --xla_backend_optimization_level=0 without LLVM's expensive
passes: most of the suite's programs run for milliseconds, and LLVM's optimisation passes would cost
more than they save. A few programs run for long enough that level 0's slower code dominates
instead; `jit_long_running` jits those at level 1 without LLVM's expensive passes, and library
functions that jit their own programs take the same settings as `compiler_options=LONG_RUNNING`
(`cac_jax.evaluate`). Measured on the 2-core CPU (shared, so noisy):

  program                                   level 0: compile + run   level 1: compile + run
  SAC bandit, 4 seeds x 3000 updates        12 s + 46 s              24 s + 12 s
  CQL bandit, 4 seeds x 500 updates         24 s + 44 s              38 s + 13 s
  MJX hopper reset_to + step, 100 states    132 s + 36 s             159 s + 0.6 s

The numbers a test checks are computed within one compiled program, so the level changes how fast
they come, not whether they pass.
"""
from __future__ import annotations

import jax

LONG_RUNNING = {"xla_backend_optimization_level": 1, "xla_llvm_disable_expensive_passes": True}


def jit_long_running(fun, **jit_kwargs):
    """`jax.jit(fun, **jit_kwargs)` compiled with the LONG_RUNNING settings."""
    return jax.jit(fun, compiler_options=LONG_RUNNING, **jit_kwargs)

