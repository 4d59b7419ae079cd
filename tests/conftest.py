import os
import tempfile

# Tests run on the CPU with few threads; keep XLA from grabbing every core per worker.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The CPU kernel on the calling thread alone: the suite runs two workers on two cores, and the
# multi-host test's processes must not fall 30 s apart (Gloo's deadline) while one waits for CPU.
os.environ.setdefault("GUIDED_JAX_KERNEL_THREADS", "1")


# Many tests compile the same programs (a training step, its evaluation, a beam search) in fresh
# closures, which JAX's in-memory cache does not share, and XLA CPU spends ~18 s on each tiny
# training step. A persistent compilation cache, keyed by the program itself, shares them
# across tests, xdist workers and the subprocesses some tests start (the resume tests: 152 -> 91
# s). JAX_COMPILATION_CACHE_DIR, if set, names its folder ("" turns it off).
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"guided_jax-test-xla-cache-{os.getuid()}")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
