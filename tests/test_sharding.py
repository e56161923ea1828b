"""Data-parallel training over two (host CPU) devices, of two vmapped seeds, equals one run on
one device."""

import json
import os
import subprocess
import sys


def test_two_devices_and_two_seeds_match_one_run_and_sample_every_shard():
    script = os.path.join(os.path.dirname(__file__), "sharded_equivalence.py")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, script], capture_output=True, text=True, env=env,
                         timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["env_steps"][0] == result["env_steps"][1] == result["env_steps"][2] > 0
    assert len(result["buffer_devices"]) == 2  # the buffer really is split
    assert result["buffer_diff"] < 1e-5, result
    assert result["agent_diff"] < 1e-3, result  # float reassociation of the gradient all-reduce
    assert result["seed_gap"] > 100 * result["agent_diff"], result  # the seeds are independent
    # Windows are drawn from the envs of both shards (envs 0-1 on one device, 2-3 the other).
    assert set(result["sampled_envs"]) == set(range(result["num_envs"])), result
