"""The IU agent: config, networks, losses, replay, learner (explicit training state), behaviour."""

from iu.agent.autograd import AutogradLearner, make_learner, resolve_learner
from iu.agent.behaviour import (SCHEDULES, Exploration, Gaussian, OrnsteinUhlenbeck, Schedule, make_exploration,
                                 make_schedule)
from iu.agent.config import AGENT_PRESETS, AgentConfig, agent_config
from iu.agent.learner import Learner, TrainingState
from iu.agent.losses import actor_loss, critic_loss, td_target
from iu.agent.networks import Actor, Critic
from iu.agent.replay import Batch, ReplayBuffer

__all__ = [
    "AgentConfig", "AGENT_PRESETS", "agent_config", "Actor", "Critic", "Batch", "ReplayBuffer", "Learner", "AutogradLearner",
    "make_learner", "resolve_learner", "TrainingState",
    "critic_loss", "actor_loss", "td_target", "OrnsteinUhlenbeck", "Gaussian", "Exploration",
    "make_exploration", "Schedule", "make_schedule",
    "SCHEDULES",
]
