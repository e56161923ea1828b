"""Planner benchmark (SPEC §5): latency, batched throughput, latency vs agents, KL early stop,
and latency vs horizon and iterations.

Times the jitted :func:`seqwm_jax.plan` (medians of repeated calls after warm-up, each call
waited on with ``block_until_ready``; the planner state is fed back so warm starts and caches
are live) and writes a JSON record with the device, jax version, date, commit and the FLOPs
per team-step implied by the network sizes.

    python -m experiments.bench.planner            # CPU: smoke sizes; GPU: smoke + paper
    python -m experiments.bench.planner --smoke    # the quick CPU check
    python -m experiments.bench.planner --sizes paper --teams 1 64 1024
    python -m experiments.bench.planner --sizes paper --skip throughput --profile /tmp/trace
    python -m experiments.bench.planner --sizes paper --skip throughput agents kl \
        --profile $OUT/ptrace --dump-hlo          # + each traced row's optimised HLO
    python -m experiments.bench.planner --sizes paper --teams 128 --skip agents kl \
        --models input_pad_multiple=1 '' layer_norm=two_pass   # WorldModelConfig A/B
    python -m experiments.bench.planner --sizes paper --teams 1 128 1024 --skip agents kl \
        --models stack_planner_networks=False '' --dump-hlo  # + each row's relayouts
    python -m experiments.bench.planner --sizes paper --teams 256 --skip latency agents kl \
        --models '' stack_planner_networks=False --profile /tmp/ptrace --profile-batched
    python -m experiments.bench.planner --sizes paper --skip latency throughput agents kl \
        --horizons 1 3 5 --iterations 2 4 6     # the paper's App. C.2 figure, left panel

FLOPs count matrix products only (2 per multiply-add), for two Q heads:
``dense`` applies every network to the full input ``[z, a, e]`` of every sample (Eq. 6 as
written); ``executed`` is what the planner runs after folding the sample-independent inputs
(the message, and ``z_0`` at ``h = 0``) into first-layer biases. Parameters are random (reward
and critic heads perturbed away from their zero init), so iterations under a KL threshold show
the mechanism and its cost, not a trained model's convergence; the return lost to early
stopping (the paper's App. C.2 figure) needs a trained agent and is not measured here
(``experiments.planner_sweep`` measures it; ``experiments.kl_figure`` draws both).
The JSON is rewritten after every row, so a run cut short keeps what it measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import os
import re
import time
from functools import partial

import jax
import jax.numpy as jnp

from experiments.bench import (
    ModelVariant,
    copy_bandwidth,
    median_ms,
    model_variant,
    provenance,
    variant_label,
)
from experiments.bench.attribute import PLANNER_SCOPES, attribute_dir
from experiments.bench.hlo import kernel_bytes, relayouts
from experiments.bench.trace import describe, trace_calls
from seqwm_jax.config import PlannerConfig, WorldModelConfig
from seqwm_jax.planner import init_planner_state, plan
from seqwm_jax.world_model import EnvSpec, WorldModel

SIZES = {
    # paper App. B Tables 1-2: N=512+24, H=3, K=6, M=64, d_z=512, MLP 512, 5 Q heads.
    "paper": (WorldModelConfig(),
              PlannerConfig(horizon=3, iterations=6, num_samples=512, num_pi_trajs=24,
                            num_elites=64)),
    # the smoke preset's sizes.
    "smoke": (WorldModelConfig(latent_dim=32, mlp_dim=64, num_enc_layers=1, num_q=2,
                               num_bins=21),
              PlannerConfig(horizon=3, iterations=3, num_samples=64, num_pi_trajs=8,
                            num_elites=16)),
}


# ----------------------------------------------------------------------------- FLOPs
def _mlp(inp: int, width: int, out: int, hidden: int = 2) -> int:
    """Multiply-adds of ``hidden`` width-``width`` layers then an output layer."""
    return inp * width + (hidden - 1) * width * width + width * out


def team_step_flops(wcfg: WorldModelConfig, spec: EnvSpec, pcfg: PlannerConfig,
                    iterations: float | None = None) -> dict[str, float]:
    """FLOPs of one planning step of one team (all agents), dense and as executed."""
    n, o, a = spec.num_agents, spec.obs_size, spec.action_size
    d, w, bins, h = wcfg.latent_dim, wcfg.mlp_dim, wcfg.num_bins, pcfg.horizon
    e = n * (d + a + 1)                      # message width
    k = pcfg.iterations if iterations is None else iterations
    enc = _mlp(o, w, d, wcfg.num_enc_layers - 1) if wcfg.num_enc_layers > 1 else o * d
    heads = wcfg.num_reward_heads

    def per_sample(first_za: int, za: int, z: int) -> tuple[int, int]:
        """(MPPI sample, actor rollout) multiply-adds given the first-layer input widths."""
        dyn_rew = lambda i: _mlp(i, w, d) + heads * _mlp(i, w, bins)  # noqa: E731
        terminal = _mlp(z, w, 2 * a) + 2 * _mlp(za, w, bins)  # π at ẑ_H, two Q heads
        sample = dyn_rew(first_za) + (h - 1) * dyn_rew(za) + terminal
        rollout = h * (_mlp(z, w, 2 * a) + dyn_rew(za)) + terminal
        return sample, rollout

    out = {}
    for name, (first_za, za, z, fold) in {
        "dense": (d + a + e, d + a + e, d + e, 0),
        # folded: e_h W_e per step for dynamics, reward heads, actor; e_H for 2 critic heads;
        # z_0 for dynamics and reward heads.
        "executed": (a, d + a, d, (h + 1) * (2 + heads) * e * w + 2 * e * w
                     + (1 + heads) * d * w),
    }.items():
        sample, rollout = per_sample(first_za, za, z)
        bcast = (h + 1) * _mlp(za, w, d) + _mlp(z, w, 2 * a)
        per_agent = (enc + fold + pcfg.num_pi_trajs * rollout + k * pcfg.num_samples * sample
                     + bcast)
        out[name] = 2.0 * n * per_agent
    return out


# ----------------------------------------------------------------------------- setup
def make_params(wm: WorldModel, key: jax.Array):
    """init_team with the zero-initialised output heads perturbed (so values differ)."""

    @jax.jit
    def init(key):
        k1, k2 = jax.random.split(key)
        params = wm.init_team(k1)
        leaves, tree = jax.tree.flatten(params)
        keys = jax.random.split(k2, len(leaves))
        leaves = [jnp.where(jnp.all(x == 0), 0.3 * jax.random.normal(kk, x.shape), x)
                  for x, kk in zip(leaves, keys, strict=True)]
        return jax.tree.unflatten(tree, leaves)

    return init(key)


PROFILED_CALLS = 10
"""Planner calls traced per row under ``--profile`` (after the timed ones)."""

_CACHE: dict = {}


def _setup(size: str, n: int, teams: int, pcfg: PlannerConfig, args,
           model: ModelVariant = ()):
    """(world model, params, obs, state, jitted step) for a configuration, built once.
    ``model``: WorldModelConfig overrides (``--models``; the padding and the LayerNorm form
    compute the same function from the same initial values, so their rows compare like for
    like)."""
    key = (size, n, teams, pcfg, args.train, args.obs_size, args.action_size, model)
    if key in _CACHE:
        return _CACHE[key]
    wcfg = dataclasses.replace(SIZES[size][0], **dict(model))
    spec = EnvSpec(n, args.obs_size, args.action_size, 300)
    wm = WorldModel(wcfg, spec)
    pkey = ("params", size, n, args.obs_size, args.action_size, model)
    if pkey not in _CACHE:
        _CACHE[pkey] = make_params(wm, jax.random.key(0))
    b = max(teams, 1)
    obs = jax.random.normal(jax.random.key(1), (b, n, spec.obs_size))
    state = init_planner_state(wm, pcfg, batch_shape=(b,))
    one = partial(plan, wm, pcfg, train=args.train)
    if teams == 0:  # one unbatched team: plan itself (its own jit)
        obs, state = obs[0], jax.tree.map(lambda x: x[0], state)
        step = lambda p, s, o, k: one(p, s, o, k, 0.99)  # noqa: E731
    else:
        step = jax.jit(jax.vmap(lambda p, s, o, k: one(p, s, o, k, 0.99),
                                in_axes=(None, 0, 0, 0)))
    _CACHE[key] = (wm, _CACHE[pkey], obs, state, step)
    return _CACHE[key]


def _precision(name: str):
    """jax.default_matmul_precision context; 'default' leaves XLA's choice (TF32 on NVIDIA)."""
    return jax.default_matmul_precision(None if name == "default" else name)


def bench_one(size: str, n: int, teams: int, pcfg_over: dict, args,
              precision: str = "default", model: ModelVariant = ()) -> dict:
    """Times one configuration; ``teams`` = 0 means one unbatched team."""
    with _precision(precision):
        return {**_bench_one(size, n, teams, pcfg_over, args, model), "precision": precision}


def action_agreement(size: str, teams: int, precisions: list[str], args) -> dict:
    """How much a matmul precision moves the planned actions, against sampling noise.

    Same parameters, states, observations and keys for every precision: mean |a_p - a_default|
    over teams, agents and action dims, beside the default precision's own spread between two
    different keys (what re-sampling the MPPI noise alone changes).
    """
    _, pcfg = SIZES[size]
    _, params, obs, state, step = _setup(size, 2, teams, pcfg, args)
    keys = jax.random.split(jax.random.key(7), teams)
    acts = {}
    for p in precisions:
        with _precision(p):
            acts[p] = step(params, state, obs, keys)[0]
    with _precision("default"):
        other = step(params, state, obs, jax.random.split(jax.random.key(8), teams))[0]
    ref = acts["default"]
    return {"teams": teams, "resample_noise": float(jnp.mean(jnp.abs(other - ref))),
            **{f"diff_{p}": float(jnp.mean(jnp.abs(a - ref))) for p, a in acts.items()}}


def model_agreement(size: str, teams: int, models: list[ModelVariant], args) -> dict:
    """How far each ``--models`` variant moves ``teams`` teams' planned actions from the
    first variant's, same parameters, states, observations and keys: the max and mean
    |a_variant - a_first|, beside the first variant's own mean spread between two different
    keys. Padding and the LayerNorm form compute the same function from the same initial
    values, so only float rounding may separate them (max ~1e-5); bf16 activations round
    more, and MPPI's elite choice can turn that into a different plan, so their mean is
    read against the resampling spread."""
    _, pcfg = SIZES[size]
    keys = jax.random.split(jax.random.key(7), teams)
    acts, resampled = {}, None
    for model in models:
        _, params, obs, state, step = _setup(size, 2, teams, pcfg, args, model)
        acts[variant_label(model)] = step(params, state, obs, keys)[0]
        if resampled is None:
            resampled = step(params, state, obs, jax.random.split(jax.random.key(8), teams))[0]
    first = acts[variant_label(models[0])]
    diffs = {label: jnp.abs(a - first) for label, a in acts.items()}
    return {"teams": teams, "resample_noise": float(jnp.mean(jnp.abs(resampled - first))),
            "max_diff": {label: float(jnp.max(d)) for label, d in diffs.items()},
            "mean_diff": {label: float(jnp.mean(d)) for label, d in diffs.items()}}


RELAYOUT_FLOOR = 65_536
"""``relayouts`` counts copies of at least this many elements (128 samples' 512 features):
the activations' relayouts, not the small per-step bookkeeping."""


def _optimised_hlo(step, teams: int, wm: WorldModel, pcfg: PlannerConfig, params, state,
                   obs, args) -> str:
    """The optimised HLO text of a row's jitted call (``plan`` itself for one unbatched team,
    else the ``vmap`` over teams)."""
    key = jax.random.key(0)
    if teams == 0:
        lowered = plan.lower(wm, pcfg, params, state, obs, key, 0.99, train=args.train)
    else:
        lowered = step.lower(params, state, obs, jax.random.split(key, teams))
    return lowered.compile().as_text()


def _save_hlo(hlo: str, out: str, label: str) -> None:
    """Writes a row's optimised HLO as ``<out>_hlo/<k>_<label>.hlo.txt.gz`` (k numbers the
    rows in order, so rows that differ only in options the label omits stay apart)."""
    directory = os.path.splitext(out)[0] + "_hlo"
    os.makedirs(directory, exist_ok=True)
    safe = re.sub(r"[^\w.-]+", "_", label)
    name = f"{len(os.listdir(directory)):02d}_{safe}.hlo.txt.gz"
    with gzip.open(os.path.join(directory, name), "wt") as f:
        f.write(hlo)


def _bench_one(size: str, n: int, teams: int, pcfg_over: dict, args,
               model: ModelVariant) -> dict:
    _, pcfg = SIZES[size]
    pcfg = dataclasses.replace(pcfg, **pcfg_over)
    wm, params, obs, state, step = _setup(size, n, teams, pcfg, args, model)
    b = max(teams, 1)

    def call(carry):
        state, key, iters = carry
        key, sub = jax.random.split(key)
        keys = sub if teams == 0 else jax.random.split(sub, b)
        _, state, info = step(params, state, obs, keys)
        return state, key, iters + jnp.mean(info.iterations)  # stays on the device

    start = time.perf_counter()
    carry = jax.block_until_ready(call((state, jax.random.key(2), jnp.zeros(()))))
    compile_s = time.perf_counter() - start  # ~0 when an earlier section compiled it
    ms, carry = median_ms(call, carry, args.reps, args.warmup)
    mean_iters = float(carry[2]) / (1 + args.warmup + args.reps)  # over every call made
    flops = team_step_flops(wm.cfg, wm.spec, pcfg, mean_iters)
    steps_per_s = b / (ms * 1e-3)
    profile = {}
    # The optimised HLO (the timed calls compiled it, so this is a cache hit): its data
    # movement per call, and beside a trace the names its kernels are attributed by.
    hlo = _optimised_hlo(step, teams, wm, pcfg, params, carry[0], obs, args) \
        if args.dump_hlo else None
    if hlo is not None:
        profile["relayouts"] = relayouts(hlo, RELAYOUT_FLOOR)
        profile["kernel_bytes"] = kernel_bytes(hlo, PLANNER_SCOPES)
        if args.profile is None:  # gzipped beside --out, to be recounted later
            _save_hlo(hlo, args.out, f"{size}_n{n}_teams{teams}_{pcfg.mode}_"
                                     f"{variant_label(model)}")
    # Single-team rows by default, where launches dominate; batched ones on request.
    if args.profile is not None and (teams == 0 or args.profile_batched):
        directory = os.path.join(args.profile,
                                 f"{size}_n{n}_{pcfg.mode}_{time.time_ns()}")
        profile["profile"] = trace_calls(call, carry, PROFILED_CALLS, directory, top=40)[1]
        if hlo is not None:
            with open(os.path.join(directory, "plan.hlo.txt"), "w") as f:
                f.write(hlo)
            profile["profile"]["phases"] = attribute_dir(directory, PROFILED_CALLS)["kernels"]
    return {
        **profile,
        "size": size, "n": n, "teams": teams, "mode": pcfg.mode, "model": variant_label(model),
        "pad": wm.cfg.input_pad_multiple, "layer_norm": wm.cfg.layer_norm,
        "kl_threshold": pcfg.kl_threshold, "horizon": pcfg.horizon,
        "iterations": pcfg.iterations, "ms": ms, "first_call_s": compile_s,
        "mean_iterations": mean_iters, "team_steps_per_s": steps_per_s,
        "flops_dense_per_team_step": flops["dense"],
        "flops_executed_per_team_step": flops["executed"],
        "tflops_dense": flops["dense"] * steps_per_s / 1e12,
        "tflops_executed": flops["executed"] * steps_per_s / 1e12,
    }


def matmul_tflops(size: int, reps: int = 10) -> float:
    """The device's measured fp32 (default precision) matmul rate, TFLOP/s."""
    x = jax.random.normal(jax.random.key(0), (size, size))
    f = jax.jit(lambda a: a @ a)
    ms, _ = median_ms(lambda c: f(x), None, reps, 2)
    return 2 * size**3 / (ms * 1e-3) / 1e12


# ----------------------------------------------------------------------------- main
def _table(rows: list[dict], cols: list[str]) -> str:
    fmt = lambda v: (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
    cells = [[fmt(r.get(c)) for c in cols] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) for i, c in enumerate(cols)]
    line = lambda xs: "  ".join(x.rjust(wd) for x, wd in zip(xs, widths, strict=True))  # noqa: E731
    return "\n".join([line(cols), line(["-" * wd for wd in widths]), *map(line, cells)])


def _parser(on_cpu: bool) -> argparse.ArgumentParser:
    """The command line; its defaults are smaller on a CPU."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true",
                        help="smoke sizes only, small batches, few repetitions (CPU check)")
    parser.add_argument("--sizes", nargs="+", choices=sorted(SIZES),
                        default=["smoke"] if on_cpu else ["smoke", "paper"],
                        help="latency sizes (throughput / n / KL sweeps use the last)")
    parser.add_argument("--teams", type=int, nargs="+",
                        default=[1, 16, 64] if on_cpu else [1, 64, 1024])
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 3, 4, 5])
    parser.add_argument("--kl", type=str, nargs="+",
                        default=["none", "0", "0.1", "0.5", "1", "2", "5"],
                        help="KL thresholds eta ('none' disables)")
    parser.add_argument("--horizons", type=int, nargs="*", default=[],
                        help="with --iterations: one team's latency at each planning horizon "
                             "H and iteration count K (the paper's App. C.2, left); off when "
                             "empty")
    parser.add_argument("--iterations", type=int, nargs="*", default=[],
                        help="MPPI iteration counts K for --horizons")
    parser.add_argument("--obs-size", type=int, default=32)
    parser.add_argument("--action-size", type=int, default=3)
    parser.add_argument("--train", action="store_true", help="plan with train=True")
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--skip", nargs="*", default=[],
                        choices=["latency", "throughput", "agents", "kl", "matmul", "agreement"],
                        help="sections to leave out; 'agreement': the 64-team action checks "
                             "between --precisions and between --models (two more compiles "
                             "each, ~40 s on a GPU at paper sizes)")
    parser.add_argument("--precisions", nargs="+", default=["default"],
                        choices=["default", "F32_F32_F32", "TF32_TF32_F32", "BF16_BF16_F32"],
                        help="matmul algorithms to time (latency, throughput) and compare")
    parser.add_argument("--models", type=model_variant, nargs="+", default=[()],
                        help="WorldModelConfig variants to time (latency, throughput), each "
                             "NAME=VALUE[,NAME=VALUE] ('' = the defaults), e.g. "
                             "input_pad_multiple=1 layer_norm=two_pass; the agents and kl "
                             "sections use the first")
    parser.add_argument("--out", default="experiments/results/bench_planner.json")
    parser.add_argument("--dump-hlo", action="store_true",
                        help="every row records its copies and transposes (relayouts) and "
                             "its kernels' bytes, from its optimised HLO; with --profile each "
                             "traced row's HLO (plan.hlo.txt) is written beside its trace, "
                             "else every row's gzipped beside --out (<out>_hlo/)")
    parser.add_argument("--profile", metavar="DIR",
                        help="also trace each single-team row's planner calls into DIR and add "
                             "their kernel statistics (experiments.bench.trace) to the row")
    parser.add_argument("--profile-batched", action="store_true",
                        help="with --profile, trace the batched (--teams) rows too: where a "
                             "variant's kernel time, not its launches, decides")
    return parser


def _plans(args: argparse.Namespace) -> dict[str, list[tuple]]:
    """Each section's rows: (size, agents, teams (0: one team unbatched), planner
    overrides, matmul precision, model variant)."""
    big, first = args.sizes[-1], args.models[0]
    variants = [(p, m) for p in args.precisions for m in args.models]
    return {
        "latency": [(s, 2, 0, {}, *v) for s in args.sizes for v in variants],
        "throughput": [(big, 2, t, {}, *v) for t in args.teams for v in variants],
        "agents": [(big, n, 0, {"mode": m}, "default", first)
                   for m in ("blocking_free", "sequential") for n in args.agents],
        "kl": [(big, 2, 0, {"kl_threshold": None if k == "none" else float(k)}, "default",
                first) for k in args.kl],
        "horizon_iterations": [(big, 2, 0, {"horizon": h, "iterations": k}, "default", first)
                               for h in args.horizons for k in args.iterations],
    }


def main() -> None:
    on_cpu = jax.default_backend() == "cpu"
    parser = _parser(on_cpu)
    args = parser.parse_args()
    if args.smoke:
        args.sizes, args.teams, args.agents = ["smoke"], [1, 16], [2, 5]
        args.kl, args.reps = ["none", "0.5", "5"], min(args.reps, 10)
    big = args.sizes[-1]

    record = {
        **provenance(), "obs_size": args.obs_size, "action_size": args.action_size,
        "train": args.train, "reps": args.reps,
        "sizes": {k: {"model": dataclasses.asdict(SIZES[k][0]),
                      "planner": dataclasses.asdict(SIZES[k][1])} for k in args.sizes},
        "flops_per_team_step_n2": {
            k: team_step_flops(SIZES[k][0], EnvSpec(2, args.obs_size, args.action_size, 300),
                               SIZES[k][1]) for k in args.sizes},
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)

    def write() -> None:  # after every row: a run cut short still leaves its numbers
        with open(args.out, "w") as f:
            json.dump(record, f, indent=1)

    if args.dump_hlo:  # the unit of each row's kernel_bytes time
        record["copy_bandwidth_gbps"] = copy_bandwidth() / 1e9
        print(f"copy bandwidth {record['copy_bandwidth_gbps']:.0f} GB/s")
    if "matmul" not in args.skip:
        record["matmul_tflops_fp32"] = matmul_tflops(1024 if on_cpu else 8192)
        print(f"matmul fp32 (default precision): {record['matmul_tflops_fp32']:.3g} TFLOP/s")
        write()
    cols = ["size", "n", "teams", "mode", "horizon", "iterations", "kl_threshold",
            "precision", "model", "ms", "mean_iterations", "team_steps_per_s", "tflops_dense",
            "tflops_executed", "first_call_s"]
    plans = _plans(args)
    check = "agreement" not in args.skip
    if check and len(args.precisions) > 1:
        record["action_agreement"] = action_agreement(
            big, 64, ["default", *[p for p in args.precisions if p != "default"]], args)
        print("actions vs default precision:", record["action_agreement"], flush=True)
        write()
    if check and len(args.models) > 1:
        record["model_agreement"] = model_agreement(big, 64, args.models, args)
        print("actions vs the first --models variant:", record["model_agreement"], flush=True)
        write()
    for name, runs in plans.items():
        if name in args.skip or not runs:
            continue
        print(f"\n== {name}", flush=True)
        rows = record[name] = []
        for size, n, teams, over, precision, model in runs:
            rows.append(bench_one(size, n, teams, over, args, precision, model))
            if "kernel_bytes" in rows[-1]:
                rows[-1]["kernel_bytes_ms"] = (rows[-1]["kernel_bytes"]["total"]
                                               / record["copy_bandwidth_gbps"] / 1e6)
            if name == "kl":
                rows[-1]["time_saved_vs_first"] = 1.0 - rows[-1]["ms"] / rows[0]["ms"]
            table = _table(rows[-1:], cols).splitlines()
            print("\n".join(table if len(rows) == 1 else table[-1:]), flush=True)
            if "profile" in rows[-1]:
                print("\n".join(describe(rows[-1]["profile"])), flush=True)
            write()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
