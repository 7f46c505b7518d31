import os
import sys
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite is dominated by XLA compiles of small programs that then run for milliseconds, so the
# CPU backend's LLVM optimisation passes cost more than they save (about a third of the wall time
# on the 2-core CI machine). The numbers the tests check are compared within one compiled
# setting, so the level does not change what passes.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
# Many tests build the same agent and trainer anew (fresh closures, so jit's in-memory cache
# misses) and compile identical programs; the persistent cache is keyed by the program text, so
# the second compile is a disk read. Entries are keyed by jax version and flags too: safe to keep.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), f"cac_jax-test-xla-cache-{os.getuid()}"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
sys.path.insert(0, os.path.dirname(__file__))
