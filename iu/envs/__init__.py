"""Environments beyond the playroom: any Gymnasium environment with a reward vector."""

from iu.envs.vector import VectorRewardEnv, load_reward_function, make_gymnasium_env, parse_env_kwargs

__all__ = ["VectorRewardEnv", "load_reward_function", "make_gymnasium_env", "parse_env_kwargs"]
