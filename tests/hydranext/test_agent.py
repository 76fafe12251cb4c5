"""The drop-in agent in a user's own highway-env loop (the README's example)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from hydranext import Agent
from sim.scenarios import make_env


def _drive(env, agent, seed=0) -> tuple[int, dict]:
    obs, info = env.reset(seed=seed)
    agent.reset(env)
    steps = 0
    while True:
        action = agent.act(env)
        assert env.action_space.contains(action)
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            return steps, info


@pytest.mark.parametrize("name", ["hydranext", "idm"])
def test_the_readme_loop_drives_highway_v0(name):
    torch.set_num_threads(1)
    env = gym.make("highway-v0", config={**Agent.env_config(), "duration": 3})
    agent = Agent.load(name)
    steps, info = _drive(env, agent)
    assert steps == 30 and not info["crashed"]
    if name == "hydranext":
        assert agent.last_step.refinement is not None  # what draw_refinement draws


def test_the_loop_drives_the_harness_roundabout():
    """Stock roundabout-v0 cannot be made with a continuous action (its reward tests
    ``action in [0, 2]``); the harness's documented wrapper can."""
    torch.set_num_threads(1)
    with pytest.raises(ValueError, match="truth value"):
        gym.make("roundabout-v0", config=Agent.env_config())
    env = make_env("roundabout-v0", duration=3)
    steps, info = _drive(env, Agent.load("hydranext"))
    assert steps == 30 and info["termination"] in ("timeout", "arrived", "crashed")


@pytest.mark.parametrize(
    "config, named",
    [
        ({}, "config['action']['type'] is 'DiscreteMetaAction'"),
        ({"policy_frequency": 5}, "config['policy_frequency'] is 5"),
        ({"simulation_frequency": 15}, "config['simulation_frequency'] is 15"),
        ({"action": {"type": "ContinuousAction"}}, "config['action']['acceleration_range']"),
    ],
)
def test_an_environment_the_agent_cannot_drive_is_named(config, named):
    base = {**Agent.env_config(), **config} if config else {}
    env = gym.make("highway-v0", config=base)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=named.replace("[", r"\[").replace("]", r"\]")):
        Agent.load("idm").reset(env)


def test_act_needs_reset():
    env = gym.make("highway-v0", config=Agent.env_config())
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        Agent.load("idm").act(env)
    assert np.asarray(Agent.env_config()["action"]["steering_range"]).shape == (2,)
