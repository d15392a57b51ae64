"""The IU agent: config, networks, losses, replay, learner (explicit training state), behaviour."""

from iu.agent.behaviour import SCHEDULES, OrnsteinUhlenbeck, Schedule, make_schedule
from iu.agent.config import AgentConfig
from iu.agent.learner import Learner, TrainingState
from iu.agent.losses import actor_loss, critic_loss, td_target
from iu.agent.networks import Actor, Critic
from iu.agent.replay import Batch, ReplayBuffer

__all__ = [
    "AgentConfig", "Actor", "Critic", "Batch", "ReplayBuffer", "Learner", "TrainingState",
    "critic_loss", "actor_loss", "td_target", "OrnsteinUhlenbeck", "Schedule", "make_schedule",
    "SCHEDULES",
]
