"""Envs handed to worker processes: SB3's SubprocVecEnv over residual envs that are already built (their base
ADRC+MPC policy pickled by its settings and rebuilt in the worker), with spawn, in a child interpreter under a
timeout, so a hang fails the test instead of the suite."""

import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("stable_baselines3")

SCRIPT = textwrap.dedent("""
    import numpy as np
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
    import wmr_gym
    from agents.residual import ResidualWrapper

    def built(seed):
        env = ResidualWrapper(gym.make("WMRTrack-v0", scenario="random", duration=0.5), base="adrc-mpc")
        env.reset(seed=seed)
        env.step(np.zeros(2, np.float32))  # the base has solved once: its solver and warm start exist
        return env

    if __name__ == "__main__":
        envs = [built(0), built(1)]
        factories = [lambda e=e: e for e in envs]
        workers = SubprocVecEnv(factories, start_method="spawn")
        local = DummyVecEnv([lambda: built(0), lambda: built(1)])
        workers.seed(5), local.seed(5)
        a, b = workers.reset(), local.reset()
        assert np.array_equal(a, b)
        for _ in range(60):  # past an episode's end: the workers reset their envs
            actions = np.full((2, 2), 0.1, np.float32)
            x, y = workers.step(actions), local.step(actions)
            assert np.allclose(x[0], y[0], atol=1e-6) and np.allclose(x[1], y[1], rtol=1e-6)
        workers.close()
        print("ok")
""")


def test_subproc_vec_env_over_built_residual_envs_with_spawn(tmp_path):
    path = tmp_path / "subproc_residual.py"
    path.write_text(SCRIPT)
    done = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-2000:]
