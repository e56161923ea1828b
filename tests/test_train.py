"""The jitted trainer end to end on a tiny pure-JAX cooperative task (tests/toy_env.py).

One Trainer, for two vmapped seeds, is shared by the tests of this module so that its
functions compile once.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy_env import Rendezvous

from seqwm_jax import checkpoint
from seqwm_jax.config import preset
from seqwm_jax.logger import read_csv
from seqwm_jax.train import PRETRAIN, SEED, Trainer, train

# By 3,200 steps every seed is at success >= 0.75 (24 seed-runs: root seeds 0-2, both Mish
# forms, with and without the suite's XLA flags; 21 at 1.0), its return -3.7 to 17.1 against
# a random team's -20.9 (forty-fourth session); at 2,400 seed 0 sat on the edge with the
# 64-sample planner (0.25-0.62 success under jax 0.10.1 and 0.10.2). Under the fused action
# rows (forty-fifth session) 10 more: success >= 0.875, returns 3.4 to 16.7.
TOTAL = 3_200
# A learned seed's return clears a random team's by this much: the lowest of the 24 above,
# -3.7 (success 0.75), is 17 above; +20 failed 2 of the 24 (-3.7 and -1.9, success 0.75 and
# 0.88), both learned teams: which seed lands low moves with float32 rounding (the Mish form,
# XLA's emitters), so the margin is not a property of one code path.
RETURN_MARGIN = 15.0


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    log_dir = str(tmp_path_factory.mktemp("runs"))
    return preset("smoke", task="rendezvous").with_(**{
        "train.log_dir": log_dir, "train.total_env_steps": TOTAL, "train.eval_every": TOTAL,
        "train.checkpoint_every": TOTAL, "train.seed_steps": 800, "train.num_seeds": 2,
        # The toy's 25-step episodes would cut nearly every 20-step target (the default) short
        # at the time-out; the learning check is calibrated with one-step targets.
        "update.n_step": 1,
        # Half the smoke planner's samples: planning is ~70% of a training iteration on 2
        # cores (1.4 of 2.0 s). Both seeds still learn (see TOTAL).
        "planner.num_samples": 32, "planner.num_elites": 8,
    })


@pytest.fixture(scope="module")
def trainer(cfg):
    return Trainer(cfg, lambda auto_reset: Rendezvous(auto_reset=auto_reset))


@pytest.fixture(scope="module")
def full_run(cfg, trainer):
    return train(cfg, trainer=trainer, progress=False)


def _random_policy_return(env: Rendezvous, episodes: int = 64) -> float:
    def episode(key):
        k_reset, k_act = jax.random.split(key)
        state = env.reset(k_reset)

        def step(state, k):
            a = jax.random.uniform(k, (env.num_agents, env.action_size), minval=-1, maxval=1)
            state = env.step(state, a)
            return state, state.reward

        _, rewards = jax.lax.scan(step, state, jax.random.split(k_act, env.episode_length))
        return rewards.sum()

    keys = jax.random.split(jax.random.key(123), episodes)
    return float(jnp.mean(jax.vmap(episode)(keys)))


def test_smoke_preset_learns_the_cooperative_task_in_every_seed(full_run, trainer):
    random_return = _random_policy_return(trainer.eval_env)
    seeds = full_run["seeds"]
    assert len(seeds) == 2
    for result in seeds:
        assert result["eval/success"] >= 0.75, seeds
        assert result["eval/return"] > random_return + RETURN_MARGIN, (seeds, random_return)
    run_dir = full_run["run_dir"]
    assert os.path.exists(os.path.join(run_dir, "config.json"))
    for k in range(2):
        for name in ("metrics.csv", "eval.csv", "learning_curve.png"):
            assert os.path.exists(os.path.join(run_dir, f"seed{k}", name)), (k, name)
    assert checkpoint.latest_step(run_dir) == TOTAL


def test_logged_reward_terms_add_up_to_the_return(full_run):
    # The toy reward is `distance` (-mean distance) + `together`; both logs decompose it.
    seed_dir = os.path.join(full_run["run_dir"], "seed0")
    rows = [r for r in read_csv(os.path.join(seed_dir, "metrics.csv")) if r["episodes"] > 0]
    assert rows
    for r in rows:
        terms = r["episode_terms/distance"] + r["episode_terms/together"]
        assert abs(terms - r["episode_return"]) < 1e-3 * (1 + abs(r["episode_return"])), r
    for r in read_csv(os.path.join(seed_dir, "eval.csv")):
        terms = r["eval/terms/distance"] + r["eval/terms/together"]
        assert abs(terms - r["eval/return"]) < 1e-3 * (1 + abs(r["eval/return"])), r
        assert r["eval/terms/together"] > 0  # the trained team meets (success needs it)


def test_iteration_traces_once_across_phases(full_run, trainer):
    # Seeding, pretraining and training iterations of both seeds ran; one compilation.
    assert full_run["iterations"] > trainer.pretrain_iters + 2
    assert trainer.traces == 1


def test_kill_and_resume_matches_an_uninterrupted_run(cfg, trainer):
    # 16 iterations: 10 seeding (800 steps), 5 pretraining, 1 training; killed in pretraining.
    total = 880
    short = cfg.with_(**{"train.total_env_steps": total, "train.eval_every": total,
                         "train.checkpoint_every": total})
    stopped = train(short, trainer=trainer, progress=False, stop_after_iterations=12)
    run_dir = stopped["run_dir"]
    restored, meta = checkpoint.restore(run_dir, stopped["state"])
    assert meta["iteration"] == 12
    # Compared on the host (np): eager jnp compiled a program per leaf shape.
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), restored, stopped["state"])
    assert all(jax.tree.leaves(same)), "the checkpoint does not hold the full state"
    clock_at_stop = read_csv(os.path.join(run_dir, "seed0", "metrics.csv"))[-1]["time_s"]
    resumed = train(short, resume=run_dir, trainer=trainer, progress=False)
    times = [r["time_s"] for r in read_csv(os.path.join(run_dir, "seed0", "metrics.csv"))]
    assert times == sorted(times) and times[12] > clock_at_stop, "the clock restarted on resume"
    uninterrupted = train(short, trainer=trainer, progress=False)
    a, b = resumed["state"], uninterrupted["state"]
    assert int(a.env_steps[0]) == int(b.env_steps[0]) == total
    assert int(a.iteration[0]) == trainer.seed_iters + trainer.pretrain_iters + 1

    def gap(x, y):  # on the host, as above
        return float(np.max(np.abs(np.float64(x) - np.float64(y)), initial=0.0))

    for part in ("agent", "buffer"):
        diff = jax.tree.map(gap, getattr(a, part), getattr(b, part))
        assert max(jax.tree.leaves(diff)) < 1e-5, part
    assert resumed["eval/return"] == uninterrupted["eval/return"]


def test_truncated_episodes_store_the_true_final_observation(cfg, trainer):
    ts = trainer.init(jax.random.key(3))
    for _ in range(4):  # 4 x 80 team steps: every env crosses a 25-step time-out
        ts, _ = trainer.iteration(ts, jnp.int32(SEED))
    d = jax.tree.map(lambda x: np.asarray(x[0]), ts.buffer.data)  # the (only) seed
    filled = int(ts.buffer.filled[0])
    end = d.end[:filled] > 0
    assert end.sum() > 0 and d.terminated.sum() == 0
    # Toy dynamics: the goal offset after a step is the old one minus speed * action.
    expected = d.obs[:filled, ..., :2] - 0.15 * np.clip(d.action[:filled], -1, 1)
    np.testing.assert_allclose(d.next_obs[:filled, ..., :2], expected, atol=1e-5)
    # ... whereas the next row's obs after an end is a reset observation.
    nxt = d.obs[1:filled][end[:-1]]
    assert not np.allclose(nxt, d.next_obs[:filled - 1][end[:-1]])


def test_mismatched_checkpoint_names_the_file(cfg, trainer, full_run, tmp_path):
    bigger = preset("smoke", task="rendezvous").with_(**{"model.latent_dim": 64})
    other = Trainer(bigger, lambda auto_reset: Rendezvous(auto_reset=auto_reset))
    # The restore only compares names, shapes and dtypes: a traced template, nothing compiled.
    template = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype),
                            jax.eval_shape(other.init, jax.random.key(0)))
    with pytest.raises(checkpoint.CheckpointError, match="checkpoints"):
        checkpoint.restore(full_run["run_dir"], template)


def test_a_time_limited_job_stops_evaluated_and_checkpointed(cfg, trainer):
    limited = cfg.with_(**{"train.time_limit_s": 1e-6})  # stops after its first iteration
    result = train(limited, trainer=trainer, progress=False)
    assert result["iterations"] == 1 and "eval/success" in result
    rows = read_csv(os.path.join(result["run_dir"], "seed0", "eval.csv"))
    assert [r["env_steps"] for r in rows] == [result["env_steps"]]
    assert checkpoint.latest_step(result["run_dir"]) == result["env_steps"]


def test_evaluation_and_planner_sweep_play_the_same_episodes(cfg, trainer):
    # One episode loop (seqwm_jax.evaluation) serves the trainer, planner_sweep and rollout
    # (MJX states only): the same parameters and key give the same episodes.
    from experiments.planner_sweep import make_evaluation

    # The trainer's evaluation of both seeds (compiled by `full_run`'s module) against the
    # sweep's of seed 0 alone.
    params = trainer.init(jax.random.key(1)).agent.params
    keys = jax.random.split(jax.random.key(7), 2)
    summary = jax.tree.map(lambda x: float(x[0]), trainer.evaluate(params, keys))
    seed0 = jax.tree.map(lambda x: x[0], params)
    sweep = make_evaluation(trainer, cfg.planner, cfg.train.eval_episodes)(seed0, keys[0])
    np.testing.assert_allclose(summary["eval/return"], float(np.mean(sweep["return"])),
                               rtol=1e-5)
    assert summary["eval/success"] == float(np.mean(sweep["success"]))
    assert summary["eval/length"] == trainer.spec.episode_length
    np.testing.assert_array_equal(sweep["length"], trainer.spec.episode_length)
    np.testing.assert_array_equal(sweep["agent_steps"],
                                  trainer.spec.episode_length * trainer.spec.num_agents)


def test_planner_sweep_idles_one_agent_and_keeps_the_others_actions():
    # `play` executes an override (the test below); the sweep's zeroes one agent's row only.
    from experiments.planner_sweep import idle_override

    acts = jnp.arange(1.0, 7.0).reshape(3, 2)
    np.testing.assert_array_equal(idle_override(1)(None, acts), [[1, 2], [0, 0], [5, 6]])


def test_planner_sweep_evaluates_each_way_of_planning_once():
    # The default sweep names its baseline four times; they are one canonical variant, while
    # a reversed order or the cache under drops are variants of their own.
    from experiments.planner_sweep import same_plans
    from seqwm_jax.config import PlannerConfig

    base = PlannerConfig()
    no_cache = PlannerConfig(use_cache=False)
    forms = {same_plans(base, None, 3), same_plans(no_cache, None, 3),
             same_plans(base, [0, 1, 2], 3)}
    assert forms == {(base, None)}
    assert same_plans(base, [2, 1, 0], 3) == (base, (2, 1, 0))
    dropping = PlannerConfig(exec_drop_prob=0.3)
    assert (same_plans(dropping, None, 3) !=
            same_plans(PlannerConfig(exec_drop_prob=0.3, use_cache=False), None, 3))


def test_an_episode_ends_at_its_first_truncated_step_and_overrides_are_executed(trainer):
    # Scanning past the env's 25 steps: the steps after the truncation are not the episode's.
    # A branch that overrides the plan with zero velocities keeps the toy agents in place.
    from seqwm_jax.evaluation import episode_sums, play, start

    params = jax.tree.map(lambda x: x[0], trainer.init(jax.random.key(1)).agent.params)
    env, wm, pcfg = trainer.eval_env, trainer.wm, trainer.cfg.planner
    length = trainer.spec.episode_length + 5

    @jax.jit
    def run(p, k):
        carry, keys = start(env, wm, pcfg, k, length)
        emit = lambda s, a, i: {"one": jnp.ones(()), "distance": s.metrics["distance"]}  # noqa: E731
        _, steps = play(env, wm, pcfg, p, carry, keys, discount=trainer.discount, emit=emit)
        _, still = play(env, wm, pcfg, p, carry, keys, discount=trainer.discount, emit=emit,
                        override=lambda s, a: jnp.zeros_like(a))
        return steps, still

    steps, still = run(params, jax.random.key(3))
    alive = np.asarray(steps["alive"])
    np.testing.assert_array_equal(alive, [1.0] * (length - 5) + [0.0] * 5)
    assert float(episode_sums({"one": steps["one"]}, steps["alive"])["one"]) == length - 5
    np.testing.assert_allclose(np.asarray(still["distance"]), float(still["distance"][0]))
    assert np.ptp(np.asarray(steps["distance"][:length - 5])) > 1e-3  # the plan does move


def test_a_window_longer_than_an_episode_is_rejected(cfg):
    with pytest.raises(ValueError, match=r"horizon \+ n_step - 1 = 32 .* episode length 25"):
        Trainer(cfg.with_(**{"update.n_step": 30}), lambda a: Rendezvous(auto_reset=a))


def test_seeding_lasts_at_least_one_window_per_env(cfg):
    no_seeding = Trainer(cfg.with_(**{"train.seed_steps": 0, "update.n_step": 20}),
                         lambda a: Rendezvous(auto_reset=a))
    assert no_seeding.window == 22  # horizon 3 + n_step 20 - 1, 10 steps per iteration
    assert [no_seeding.phase(0, i) for i in range(4)] == [SEED, SEED, SEED, PRETRAIN]


def test_a_seed_policy_plays_the_seeding_phase(cfg, trainer):
    # Constructing a trainer compiles nothing; with jit off, `lax.cond` runs only the
    # seeding branch, so this checks the hook without compiling the planner again.
    n, a = trainer.spec.num_agents, trainer.spec.action_size
    calls = []

    def hold_still(states, key):
        calls.append(states.obs.shape)
        return jnp.zeros((states.obs.shape[0], n, a))

    scripted = Trainer(cfg, lambda auto_reset: Rendezvous(auto_reset=auto_reset),
                       seed_policy=hold_still)
    ts = jax.tree.map(lambda x: x[0], trainer.init(jax.random.key(2)))  # one seed
    with jax.disable_jit():
        _, chunk = scripted._collect(ts, jax.random.key(0), jnp.bool_(True))
        _, uniform = trainer._collect(ts, jax.random.key(0), jnp.bool_(True))
    steps, envs = cfg.train.steps_per_iter, cfg.train.num_envs
    assert calls == [(envs, n, trainer.spec.obs_size)] * steps
    np.testing.assert_array_equal(chunk.action, 0.0)
    np.testing.assert_allclose(chunk.next_obs, chunk.obs, atol=1e-6)  # nobody moved
    assert uniform.action.shape == (steps, envs, n, a) and np.abs(uniform.action).max() > 0.5
