"""The one episode loop behind evaluation, experiment traces and recordings."""

from services.env.config import load_scenario
from services.env.rollout import rollout
from services.env.world import World
from services.uav.policies import make_policy


def test_the_hook_sees_the_reset_then_every_step_and_a_seed_replays_the_episode():
    cfg = load_scenario("tiny")
    world, seen = World(cfg), []
    hook = lambda w, info: seen.append((w.t, info is None))  # noqa: E731
    first = rollout(world, make_policy("random", cfg, 0), 7, hook)
    assert seen == [(0, True)] + [(t, False) for t in range(1, cfg.max_steps + 1)]
    assert first["seed"] == 7 and first["steps"] == cfg.max_steps and first["agent_steps_per_s"] > 0
    again = rollout(world, make_policy("random", cfg, 123), 7)  # the policy is reset with the episode's seed
    other = rollout(world, make_policy("random", cfg, 0), 8)
    strip = lambda m: {k: v for k, v in m.items() if k != "agent_steps_per_s"}  # noqa: E731
    assert strip(again) == strip(first) and strip(other) != strip(first)


def test_a_step_limit_stops_the_episode_there_and_the_same_steps_match_a_full_run():
    cfg = load_scenario("tiny")
    policy = make_policy("greedy", cfg, 3)
    seen = []
    short = rollout(World(cfg), policy, 3, lambda w, info: seen.append(w.t), steps=5)
    assert short["steps"] == 5 and seen[-1] == 5
    steps = []
    rollout(World(cfg), policy, 3, lambda w, info: steps.append(w.stats.found[0]))
    assert steps[5] == short["survivors_found"]  # the first five steps of the full run found as many
