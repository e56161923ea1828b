"""A reproducer of the XLA:CPU hang that the hand tasks work around, without MuJoCo.

The hand tasks hung at 32+ envs per batch on this project's 2-core box until ``envs_mjx.make``
turned XLA:CPU's concurrency-optimised scheduler off for them (docs/DECISIONS.md, "The
hands' CPU hang"). This script shows the same hang in a program of a few lines: two
independent batched triangular solves (the ``solve_triangular`` that MJX's Cholesky solves
end in) inside a ``lax.scan``. With the scheduler on (XLA's default), some processes never
finish: they sit at 0% CPU after compiling, every time at random. With it off, all finish.
One solve per step never hangs, nor does a Cholesky factorisation or an LU factorisation on
its own (2-core box, jax 0.10.2, thirty-eighth session), so the hang looks like two
concurrently scheduled LAPACK custom calls that each split their batch over the same
intra-op thread pool.

Each trial is a fresh process (XLA reads its flags once, at start-up) that is killed after
``--timeout-s``; a killed trial counts as hung. Use it to tell whether a new jaxlib still
needs the workaround, or to file the bug upstream:

    python -m experiments.cpu_scheduler_hang [--trials 8] [--timeout-s 15] [--batch 32] [--n 60]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

from envs_mjx.registry import SERIAL_CPU_SCHEDULER

SCHEDULER_FLAG = SERIAL_CPU_SCHEDULER.split("=")[0]

_PROGRAM = """
import jax, jax.numpy as jnp
batch, n, streams, length = {batch}, {n}, {streams}, {length}
def step(x):
    return x + 1e-3 * jax.scipy.linalg.solve_triangular(jnp.tril(x), x, lower=True)
def spd(key):
    a = jax.random.normal(key, (batch, n, n))
    return a @ a.transpose(0, 2, 1) + n * jnp.eye(n)
@jax.jit
def run(xs):
    return jax.lax.scan(lambda c, _: (tuple(step(x) for x in c), None), xs, None, length=length)[0]
jax.block_until_ready(run(tuple(spd(jax.random.key(i)) for i in range(streams))))
"""


def trial(program: str, scheduler_on: bool, timeout_s: float) -> bool:
    """Runs ``program`` on the CPU in a fresh process; True when it finished in time."""
    flag = f"{SCHEDULER_FLAG}={str(scheduler_on).lower()}"
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=" ".join(f for f in (os.environ.get("XLA_FLAGS", ""), flag) if f))
    try:
        done = subprocess.run([sys.executable, "-c", program], env=env, timeout=timeout_s,
                              capture_output=True, text=True)
    except subprocess.TimeoutExpired:
        return False
    if done.returncode != 0:
        raise RuntimeError(f"the program failed (not a hang):\n{done.stderr[-2000:]}")
    return True


def main(argv: list[str] | None = None) -> dict[str, int]:
    """Counts the hung trials with the scheduler on and off; prints and returns them."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=8, help="processes per setting")
    parser.add_argument("--timeout-s", type=float, default=15.0,
                        help="a trial still running after this long counts as hung")
    parser.add_argument("--batch", type=int, default=32, help="matrices per solve")
    parser.add_argument("--n", type=int, default=60, help="matrix size (a hand scene's nv)")
    parser.add_argument("--streams", type=int, default=2, help="independent solves per step")
    parser.add_argument("--length", type=int, default=10, help="scan steps")
    parser.add_argument("--settings", nargs="+", choices=("on", "off"), default=["on", "off"])
    args = parser.parse_args(argv)
    program = _PROGRAM.format(batch=args.batch, n=args.n, streams=args.streams,
                              length=args.length)
    hung = {}
    for setting in args.settings:
        hung[setting] = sum(not trial(program, setting == "on", args.timeout_s)
                            for _ in range(args.trials))
        print(f"scheduler {setting}: {hung[setting]} of {args.trials} trials hung", flush=True)
    return hung


if __name__ == "__main__":
    main()
