"""Typed, frozen configuration for SeqWM-JAX.

Every option is a field of a frozen dataclass with a docstring; the dataclasses are the CLI
(``python -m seqwm_jax.train --help``, via tyro) and are static (hashable) arguments of the
jitted functions, so no dict config ever reaches traced code. Bad values raise ``ValueError``
naming the field.

Defaults are the paper's (App. B, Tables 1-2); ``preset("smoke")`` shrinks everything so that a
2-core CPU trains a task in about a minute.
"""

from __future__ import annotations

import ast
import dataclasses
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

MessageMode = Literal["seq", "dec", "cen"]
TwoHotSpace = Literal["symlog", "value"]
LayerNormForm = Literal["fast", "two_pass"]
ActivationDtype = Literal["float32", "bfloat16"]
MishForm = Literal["tanh_softplus", "rational"]
PlannerMode = Literal["sequential", "blocking_free"]
MatmulPrecision = Literal["default", "F32_F32_F32", "TF32_TF32_F32", "BF16_BF16_F32"]


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        if getattr(obj, name) <= 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be > 0, got {getattr(obj, name)!r}")


def _non_negative(obj: Any, *names: str) -> None:
    for name in names:
        if getattr(obj, name) < 0:
            raise ValueError(
                f"{type(obj).__name__}.{name} must be >= 0, got {getattr(obj, name)!r}")


def _in_unit_interval(obj: Any, *names: str, closed_right: bool = True) -> None:
    for name in names:
        v = getattr(obj, name)
        ok = 0.0 <= v <= 1.0 if closed_right else 0.0 <= v < 1.0
        if not ok:
            raise ValueError(f"{type(obj).__name__}.{name} must lie in [0, 1], got {v!r}")


def _one_of(obj: Any, name: str, choices: tuple[str, ...]) -> None:
    v = getattr(obj, name)
    if v not in choices:
        raise ValueError(f"{type(obj).__name__}.{name} must be one of {choices}, got {v!r}")


@dataclass(frozen=True)
class WorldModelConfig:
    """Sizes of the agent-wise world model (paper Eq. 2; TD-MPC2 layers)."""

    latent_dim: int = 512
    """d_z: size of each agent's latent state z^i (SimNorm-ed)."""
    mlp_dim: int = 512
    """Width of every hidden layer (encoder, dynamics, reward, critic, actor)."""
    num_enc_layers: int = 2
    """Layers of the encoder E^i (the last maps to the latent), as in TD-MPC2."""
    simnorm_dim: int = 8
    """Group size of SimNorm on latents; latent_dim must be a multiple of it."""
    num_q: int = 5
    """Critic ensemble heads per agent; TD targets use the min of 2 random heads."""
    num_reward_heads: int = 1
    """Independently initialised reward heads per agent, each trained on the same targets;
    the model's reward is their mixture, and more than one lets the planner penalise their
    disagreement (PlannerConfig.reward_pessimism). 1 is the paper's model."""
    num_bins: int = 101
    """Bins of the two-hot discrete regression of reward and Q (in symlog space)."""
    two_hot_space: TwoHotSpace = "symlog"
    """Where the two-hot is linear, on the same symlog-spaced bins. 'symlog' (TD-MPC2, the
    paper): mass linear in symlog(y), the value read as symexp of the expected bin centre, so
    an uncertain prediction reads symexp(E[symlog y]), above E[y] for negative targets and
    below it for positive ones. 'value': mass linear in y over the bin values symexp(centre),
    the value read as their expectation, so a mixture of targets reads their mean."""
    vmin: float = -10.0
    """Lower edge of the two-hot support, in symlog space."""
    vmax: float = 10.0
    """Upper edge of the two-hot support, in symlog space."""
    dropout: float = 0.01
    """Dropout on the critic's first layer (train time only)."""
    log_std_min: float = -10.0
    """Lower clamp of the actor's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clamp of the actor's log standard deviation."""
    message_mode: MessageMode = "seq"
    """'seq': predecessors' predicted (z', a) (SeqWM); 'dec': no message (DecWM ablation);
    'cen': every agent's current (z, a) (centralised baseline)."""
    input_pad_multiple: int = 8
    """Zero-pads every network's input features to a multiple of this (1: none). The same
    function and initial values; only the first kernels gain zero rows. The inputs are
    ``d_z + A + n (d_z + A + 1)`` wide (1,547 for Gate at paper sizes), and a float32 GPU
    matmul with a width that is not a multiple of 4 runs unvectorised kernels; 8 aligns them
    (H200: +18% updates/s, +17% collected env steps/s, docs/PERFORMANCE.md). Checkpoints
    need the value they were trained with; a saved config.json from before this field
    existed loads as 1, what it trained with (``train.config_from_json``)."""

    layer_norm: LayerNormForm = "two_pass"
    """How every LayerNorm computes its variance; the same function and parameters either
    way. 'two_pass': ``mean((x − μ)²)``, scaled after normalising, the form XLA's GPU
    normalisation fusion matches (H200: the planner's step launches 1,142 kernels instead of
    1,426 and takes 5.59 instead of 6.64 ms, docs/PERFORMANCE.md). 'fast': flax's
    ``E[x²] − E[x]²`` (three kernels per LayerNorm on the GPU); a saved config.json from
    before this field existed loads as 'fast', what it trained with."""

    split_first_layer: bool = False
    """Every network's first layer as one matmul per input (``z``, ``a``, the message
    ``e``) summed, instead of one over their concatenation: the same function and
    parameters (``networks.SplitDense``). Backpropagation then forms input gradients only for
    the inputs that carry one (the latent in the model loss, the action in the actor's)
    instead of the full 1,552-wide input: 14% fewer update FLOPs at paper sizes
    (docs/PERFORMANCE.md), at the price of three matmuls per first layer. Timed level
    (H100: 87.7 against 88.6 updates/s): the update waits on memory traffic, not FLOPs.
    Planning, TD targets and messages keep the concatenated layers (``WorldModel.inference``)."""

    stack_planner_networks: bool = True
    """In the planner, networks that read the same input run as one stacked network: the
    dynamics with the reward heads, and the two drawn critic heads (``networks.stacked_hidden``:
    the first layers as one matmul against their kernels side by side, every further hidden
    layer as one batched matmul, each LayerNorm + Mish once for all). The same function and
    parameters. One unbatched team's step is launch-bound, and this is about 4 fewer GPU
    kernels per MPPI horizon step: 6.48 -> 5.56 ms per planning step at paper sizes (H100).
    Under ``vmap`` over 128 teams (training's collection) it times the same (102.4 ms):
    XLA:GPU's layouts absorb the copies between the team and member axes that XLA:CPU
    inserts (on the CPU, at smoke sizes, its timings are mixed; docs/PERFORMANCE.md).
    Batches of 256 teams or more plan 2-4% faster without it (H100).
    Training's update is unchanged. A saved config.json
    from before this field existed loads as False."""

    fuse_action_rows: bool = True
    """How the planner's stacked first layers (``stack_planner_networks``) read a sample's
    action: the latent as a matmul, the A action columns' kernel rows added as A
    multiply-adds (``networks.rank_update``) that XLA fuses into the LayerNorm kernel that
    follows; False: one matmul over the padded ``[z, a]``, a concatenation written out and
    read back in every horizon step. The same function and parameters, to float rounding.
    Timed (H100): 1,024 teams 736.4 -> 689.3 ms in float32 (1,388 -> 1,251 GB moved), 384.1
    -> 371.3 ms with bf16 activations; training's collection 1,360 -> 1,443 env steps/s
    (docs/PERFORMANCE.md, "Forty-fifth session"). It costs A multiply-adds per hidden unit,
    counted still ahead for the hands' 26 (docs/DECISIONS.md; timed for the quadrupeds' 3
    only). No effect with ``stack_planner_networks=False``, whose networks run their own
    modules. A saved config.json from before this field existed loads as False."""

    activation_dtype: ActivationDtype = "float32"
    """The dtype of the hidden layers' activations, in training and planning alike.
    'bfloat16': every hidden layer's matmul reads bf16 inputs and weights (the parameters
    stay float32) and writes bf16, its LayerNorm computes its statistics in float32 and
    writes bf16, Mish writes bf16; every network's output (latents, logits, actions) is
    float32. Why: the update and the batched planner are bound by the bytes their kernels
    move, nearly all of it float32 activations and their gradients (H100: 22.9 GB per
    update, 82% of its time; docs/PERFORMANCE.md, "Bytes"); bf16 halves them. Timed (H100):
    88.2 -> 108.7 updates/s, 1,272 -> 1,853 collected env steps/s, the losses level, and 3 Gate
    seeds learn with it as with float32; off until the other tasks' learning runs are in
    (docs/RESULTS.md)."""

    mish: MishForm = "rational"
    """How every hidden layer computes Mish; the same function (float32 results within ~5e-7
    relative) and parameters either way. 'rational': x·n/(n+2) with n = eˣ(eˣ+2)
    (``math.mish_rational``), one exponential and a division per element. 'tanh_softplus':
    ``jax.nn.mish``, x·tanh(softplus(x)), an exponential, a log1p and a tanh. Why: the batched
    planner evaluates Mish on 81 G elements per 1,024-team step, and its LayerNorm + Mish
    kernels wait on that arithmetic (H200: 1,024 teams 731.5 -> 670.4 ms in float32, 495.8 ->
    356.5 ms with bf16 activations; 128 teams 95.1 -> 87.9 ms; one team level;
    docs/PERFORMANCE.md, "Forty-fourth session"). A saved config.json from before this field
    existed loads as 'tanh_softplus', what it trained with."""

    def __post_init__(self) -> None:
        _positive(self, "latent_dim", "mlp_dim", "num_enc_layers", "simnorm_dim", "num_q",
                  "num_reward_heads", "input_pad_multiple")
        _one_of(self, "layer_norm", ("fast", "two_pass"))
        _one_of(self, "activation_dtype", ("float32", "bfloat16"))
        _one_of(self, "mish", ("tanh_softplus", "rational"))
        if self.latent_dim % self.simnorm_dim:
            raise ValueError(
                f"WorldModelConfig.latent_dim ({self.latent_dim}) must be a multiple of "
                f"simnorm_dim ({self.simnorm_dim})"
            )
        if self.num_q < 2:
            raise ValueError(f"WorldModelConfig.num_q must be >= 2, got {self.num_q}")
        if self.num_bins < 2:
            raise ValueError(f"WorldModelConfig.num_bins must be >= 2, got {self.num_bins}")
        if not self.vmin < self.vmax:
            raise ValueError(f"WorldModelConfig.vmin ({self.vmin}) must be < vmax ({self.vmax})")
        _in_unit_interval(self, "dropout", closed_right=False)
        if not self.log_std_min < self.log_std_max:
            raise ValueError("WorldModelConfig.log_std_min must be < log_std_max")
        _one_of(self, "message_mode", ("seq", "dec", "cen"))
        _one_of(self, "two_hot_space", ("symlog", "value"))


@dataclass(frozen=True)
class UpdateConfig:
    """Losses and optimisation of one sequential update (paper Eq. 3-5, App. B Table 2)."""

    batch_size: int = 1000
    """Sub-trajectories per gradient update."""
    horizon: int = 3
    """H: latent rollout length of the consistency/reward/Q losses."""
    lr: float = 5e-4
    """Adam learning rate."""
    enc_lr_scale: float = 0.3
    """Encoder learning rate = lr * enc_lr_scale."""
    grad_clip: float = 20.0
    """Global-norm gradient clip per agent."""
    rho: float = 0.5
    """Temporal weight rho^t of the rollout losses."""
    consistency_coef: float = 20.0
    """c_dyn: latent consistency loss weight."""
    reward_coef: float = 0.1
    """c_rew: reward soft cross-entropy weight."""
    value_coef: float = 0.1
    """c_q: Q soft cross-entropy weight."""
    entropy_coef: float = 1e-4
    """alpha: actor entropy coefficient (HASAC, Eq. 5)."""
    tau: float = 0.01
    """Polyak rate of the target critics."""
    discount: float | None = None
    """gamma; None derives it from the episode length as TD-MPC2 does."""
    n_step: int = 20
    """n of the n-step TD target (paper Table 2: 20; 1 = TD-MPC2's one-step bootstrap); a
    sampled window holds horizon + n_step - 1 transitions and may cross an episode's end,
    where the targets stop (cut short, bootstrapped at a time-out's final observation).
    docs/DECISIONS.md gives the measured comparison behind the default."""
    td_lambda: float = 1.0
    """lambda of a TD(lambda) target truncated at n_step (losses.lambda_td_target): the k-step
    returns k = 1..n_step averaged with weights (1 - lambda) lambda^(k-1); 1 is the plain
    n-step return. Below 1 the target bootstraps at every step of the window, so the update
    encodes and evaluates the policy at horizon + n_step times instead of 2 horizon + 1."""
    comm_drop_prob: float = 0.0
    """Training-time probability of dropping each message slot (MAE-style masking)."""
    random_order: bool = True
    """Draw a random agent permutation per batch (paper: 'randomly permute the order')."""

    def __post_init__(self) -> None:
        _positive(self, "batch_size", "horizon", "lr", "grad_clip", "n_step")
        _non_negative(self, "enc_lr_scale", "consistency_coef", "reward_coef", "value_coef",
                      "entropy_coef")
        _in_unit_interval(self, "rho", "tau", "td_lambda")
        _in_unit_interval(self, "comm_drop_prob")
        if self.discount is not None and not 0.0 < self.discount <= 1.0:
            raise ValueError(f"UpdateConfig.discount must lie in (0, 1], got {self.discount!r}")


@dataclass(frozen=True)
class PlannerConfig:
    """Sequential MPPI planner (paper §4.2, App. A, Table 1)."""

    horizon: int = 3
    """H: planning horizon (steps)."""
    iterations: int = 6
    """K: MPPI iterations per agent and control step."""
    num_samples: int = 512
    """N_p: Gaussian action sequences per iteration."""
    num_pi_trajs: int = 24
    """N_a: action sequences rolled out from the actor."""
    num_elites: int = 64
    """M: elites kept per iteration."""
    temperature: float = 0.5
    """tau of the elite weights exp(tau (V - max V)) (Eq. 8)."""
    min_std: float = 0.05
    """Lower clip of the sampling standard deviation."""
    max_std: float = 2.0
    """Upper clip (and initial value) of the sampling standard deviation."""
    cutoff_ratio: float | None = 0.2
    """f_c/f_s of the first-order Butterworth noise filter (App. A.2); None disables it."""
    kl_threshold: float | None = None
    """eta of the KL early stop; None runs all K iterations."""
    mode: PlannerMode = "sequential"
    """'sequential' (agents plan in order) or 'blocking_free' (all at once from caches)."""
    exec_drop_prob: float = 0.0
    """Per-step, per-link probability that a predecessor's message is lost at execution."""
    use_cache: bool = True
    """On a lost message use the predecessor's cached trajectory shifted by one step
    (communication cache, §4.2); False leaves the slot empty."""
    value_optimism: float = 0.0
    """kappa >= 0: while collecting training data, the terminal value is the mean of the two
    critic heads plus kappa times half their disagreement (1: the larger head), an optimism
    bonus where the heads have not yet agreed; evaluation always uses kappa = 0. 0 is the
    paper's planner (docs/RESULTS.md: an exploration arm for Gate's value trap)."""
    reward_pessimism: float = 0.0
    """beta >= 0: every predicted step scores the reward heads' mixture minus beta times the
    heads' standard deviation, so plans avoid where the reward model has no data to agree on
    (needs WorldModelConfig.num_reward_heads > 1); in training and evaluation alike. 0 is
    the paper's planner (docs/RESULTS.md: an arm for Gate-4's unseen wall contacts)."""

    def __post_init__(self) -> None:
        _positive(self, "horizon", "iterations", "num_samples", "num_elites", "temperature",
                  "min_std", "max_std")
        _non_negative(self, "num_pi_trajs", "value_optimism", "reward_pessimism")
        if self.num_elites > self.num_samples + self.num_pi_trajs:
            raise ValueError(
                f"PlannerConfig.num_elites ({self.num_elites}) must be <= num_samples + "
                f"num_pi_trajs ({self.num_samples + self.num_pi_trajs})"
            )
        if self.min_std > self.max_std:
            raise ValueError("PlannerConfig.min_std must be <= max_std")
        if self.cutoff_ratio is not None and not 0.0 < self.cutoff_ratio < 0.5:
            raise ValueError(
                f"PlannerConfig.cutoff_ratio must lie in (0, 0.5) (below Nyquist) or be None, "
                f"got {self.cutoff_ratio!r}"
            )
        if self.kl_threshold is not None and self.kl_threshold < 0:
            raise ValueError(f"PlannerConfig.kl_threshold must be >= 0 or None, got "
                             f"{self.kl_threshold!r}")
        _one_of(self, "mode", ("sequential", "blocking_free"))
        _in_unit_interval(self, "exec_drop_prob")


@dataclass(frozen=True)
class TrainConfig:
    """The data-collection / training schedule (TD-MPC2 style, vectorised)."""

    num_envs: int = 128
    """Environments stepped in parallel (vmapped) by the planner."""
    steps_per_iter: int = 10
    """Control steps per environment collected in one jitted iteration."""
    total_env_steps: int = 1_000_000
    """Team env steps to collect (summed over environments)."""
    seed_steps: int = 5_000
    """Random-action team steps collected before learning starts (>= one episode per env)."""
    utd_ratio: float = 0.05
    """Gradient updates per collected team step (updates per iter = utd * num_envs * steps)."""
    buffer_size: int = 1_000_000
    """Replay capacity in team transitions."""
    eval_every: int = 40_000
    """Evaluate every this many env steps."""
    eval_episodes: int = 32
    """Parallel evaluation episodes (planner mean actions, fixed agent order)."""
    pretrain_updates: int = 1_000
    """Gradient updates on the seed data before planner-driven collection starts."""
    checkpoint_every: int = 100_000
    """Checkpoint every this many env steps (and at the end)."""
    log_dir: str = "runs"
    """Root of runs/<task>/<timestamp>/."""
    devices: int = 0
    """Local devices to train on, data-parallel over envs and batch (0 = all)."""
    time_limit_s: float | None = None
    """Stop (after a checkpoint) once the job has run this long; continue with --resume."""
    compile_cache: bool = True
    """CLI runs keep compiled programs in <log_dir>/.jax_cache (JAX's persistent compilation
    cache; $JAX_COMPILATION_CACHE_DIR wins), so a repeated config skips its compilation."""
    num_seeds: int = 1
    """Independent runs trained together in one program (vmapped): each has its own agent,
    envs, buffer and keys; run k draws from fold_in(key(seed), k)."""
    matmul_precision: MatmulPrecision = "default"
    """Algorithm of the float32 matmuls in collection, updates and evaluation: 'default'
    (TF32 tensor cores on NVIDIA GPUs), 'F32_F32_F32' (exact float32) or 'BF16_BF16_F32'
    (bfloat16 inputs, float32 accumulation); see jax.default_matmul_precision."""

    def __post_init__(self) -> None:
        _positive(self, "num_envs", "steps_per_iter", "total_env_steps", "buffer_size",
                  "eval_every", "eval_episodes", "checkpoint_every", "num_seeds")
        _non_negative(self, "seed_steps", "utd_ratio", "pretrain_updates", "devices")
        _one_of(self, "matmul_precision", typing.get_args(MatmulPrecision))


@dataclass(frozen=True)
class Config:
    """Everything one SeqWM run needs."""

    task: str = "gate"
    """Environment name (see envs_mjx.TASKS)."""
    seed: int = 0
    """Root PRNG seed."""
    model: WorldModelConfig = field(default_factory=WorldModelConfig)
    update: UpdateConfig = field(default_factory=UpdateConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    env_options: tuple[str, ...] = ()
    """Task option overrides as NAME=VALUE strings (Python literals), passed to envs_mjx.make."""

    def __post_init__(self) -> None:
        if not self.task:
            raise ValueError("Config.task must name a task")
        env_overrides(self)  # validates the NAME=VALUE syntax early
        if self.planner.reward_pessimism > 0 and self.model.num_reward_heads < 2:
            raise ValueError(
                f"PlannerConfig.reward_pessimism ({self.planner.reward_pessimism}) needs "
                f"WorldModelConfig.num_reward_heads >= 2, got {self.model.num_reward_heads}")

    def with_(self, **overrides: Any) -> Config:
        """A copy with (dotted) fields replaced; see :func:`replace`."""
        return replace(self, **overrides)


def env_overrides(cfg: Config) -> dict[str, Any]:
    """Parses ``cfg.env_options`` (``NAME=VALUE``) into keyword overrides for envs_mjx.make."""
    return parse_assignments(cfg.env_options, "Config.env_options")


def parse_assignments(items: Sequence[str], what: str) -> dict[str, Any]:
    """``NAME=VALUE`` strings -> ``{NAME: value}``, each value a Python literal or else the bare
    string (a mode name); a malformed item raises ``ValueError`` naming ``what``."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"{what} entries must be NAME=VALUE, got {item!r}")
        try:
            out[name] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[name] = value
    return out


def _smoke() -> Config:
    model = WorldModelConfig(latent_dim=32, mlp_dim=64, num_enc_layers=1, num_q=2, num_bins=21)
    update = UpdateConfig(batch_size=64, horizon=3, lr=3e-3)
    planner = PlannerConfig(horizon=3, iterations=3, num_samples=64, num_pi_trajs=8,
                            num_elites=16)
    train = TrainConfig(num_envs=8, steps_per_iter=10, total_env_steps=6_000, seed_steps=800,
                        utd_ratio=0.25, buffer_size=20_000, eval_every=2_000, eval_episodes=8,
                        pretrain_updates=100, checkpoint_every=2_000)
    return Config(model=model, update=update, planner=planner, train=train)


PRESETS = {"default": Config, "smoke": _smoke}


def preset(name: str, **overrides: Any) -> Config:
    """Returns a named preset, with top-level fields replaced by ``overrides``."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid presets: {sorted(PRESETS)}")
    return replace(PRESETS[name](), **overrides)


def replace(obj: Any, **overrides: Any) -> Any:
    """``dataclasses.replace`` that names a misspelled field in its ``ValueError``.

    Nested fields take dotted names: ``replace(cfg, **{"planner.iterations": 2})``.
    """
    return _replace(obj, overrides, "")


def _replace(obj: Any, overrides: dict[str, Any], path: str) -> Any:
    """:func:`replace` of the config at dotted ``path`` (for the error message)."""
    direct: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    valid = {f.name for f in dataclasses.fields(obj)}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if head not in valid:
            raise ValueError(f"unknown option {path + key!r} for {type(obj).__name__}; "
                             f"valid: {sorted(valid)}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[head] = value
    for head, sub in nested.items():
        direct[head] = _replace(direct.get(head, getattr(obj, head)), sub, f"{path}{head}.")
    return dataclasses.replace(obj, **direct)


def discount_from_episode_length(episode_length: int, denom: float = 5.0,
                                 gamma_min: float = 0.95, gamma_max: float = 0.995) -> float:
    """TD-MPC2's heuristic: gamma = (T/denom - 1) / (T/denom), clipped to [min, max]."""
    frac = episode_length / denom
    return float(min(max((frac - 1.0) / frac, gamma_min), gamma_max))
