"""A tiny env for the loop's edge cases: every episode terminates at the very step its time limit truncates it
(as Hopper and Walker2d can), so no env of that step needs a truncation bootstrap."""
import gymnasium as gym
import numpy as np


class BothEndsEnv(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.normal(size=3), {}

    def step(self, action):
        self.t += 1
        return self.np_random.normal(size=3), float(action.sum()), self.t >= 10, False, {}


gym.register("BothEnds-v0", entry_point=BothEndsEnv, max_episode_steps=10)
