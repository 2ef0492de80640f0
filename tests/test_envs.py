"""Environments: observation format, action repeat, time limits, life loss, auto-reset, names."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from twister_jax.envs import ENV_FAMILIES, make_env
from twister_jax.envs import catch as catch_lib
from twister_jax.envs.atari import (
    ATARI100K_GAMES,
    ATARI100K_SCORES,
    AtariEnv,
    atari_from_seeds,
    has_reference_scores,
    human_normalized_score,
)
from twister_jax.envs.base import sub_seeds
from twister_jax.train import score_entry


def assert_pixels(ts, n):
    assert ts.obs.shape == (n, 64, 64, 3) and ts.obs.dtype == np.uint8
    assert ts.reward.shape == (n,) and ts.reward.dtype == np.float32
    for flag in (ts.is_first, ts.is_last, ts.is_terminal):
        assert flag.shape == (n,) and flag.dtype == bool


# ---------------------------------------------------------------------------------------- Atari


def test_atari_format_and_frame_skip():
    env = make_env("atari:pong", num_envs=2, seed=0)
    assert env.action_spec.discrete and env.action_spec.dim == 6  # Pong's minimal action set
    ts = env.reset()
    assert_pixels(ts, 2)
    assert ts.is_first.all() and not ts.is_last.any() and (ts.reward == 0).all()
    frames = [e.frame_number for e in env.envs]
    assert all(0 <= f <= 30 for f in frames)  # the random no-ops
    for _ in range(5):
        ts = env.step(np.array([0, 3]))
        assert not ts.is_first.any()
        frames, before = [e.frame_number for e in env.envs], frames
        assert [f - b for f, b in zip(frames, before, strict=True)] == [4, 4]
    assert_pixels(ts, 2)
    assert ts.obs.std() > 0  # a picture, not a blank


def test_atari_max_pool_and_area_resize():
    env = AtariEnv("pong", seed=0)
    env.reset()
    env.step(0)
    pooled = np.maximum(env._frames[0], env._frames[1])
    h, w = pooled.shape[:2]
    assert (h, w) == (210, 160)
    obs = env.step(0).obs
    pooled = np.maximum(env._frames[0], env._frames[1])
    # A box filter from 210x160 to 64x64 averages each output pixel over its input area.
    expected = exact_area_resize(pooled)
    assert np.abs(obs.astype(float) - expected).max() <= 0.5 + 1e-3  # rounding only


def exact_area_resize(frame: np.ndarray) -> np.ndarray:
    """Exact area resize (210, 160, 3) -> (64, 64, 3) by overlap-weighted averaging."""

    def weights(n_in, n_out):
        edges = np.linspace(0, n_in, n_out + 1)
        lo, hi = edges[:-1, None], edges[1:, None]
        pix = np.arange(n_in)[None]
        overlap = np.clip(np.minimum(hi, pix + 1) - np.maximum(lo, pix), 0, None)
        return overlap / overlap.sum(1, keepdims=True)

    wy, wx = weights(frame.shape[0], 64), weights(frame.shape[1], 64)
    return np.einsum("ai,bj,ijc->abc", wy, wx, frame.astype(float))


def test_atari_seeded():
    a, b, c = (make_env("atari:breakout", 1, seed) for seed in (7, 7, 8))
    runs = []
    for env in (a, b, c):
        env.reset()
        runs.append([env.envs[0].frame_number] + [env.step(np.array([1])).obs for _ in range(20)])
    np.testing.assert_array_equal(np.stack(runs[0][1:]), np.stack(runs[1][1:]))
    assert runs[0][0] == runs[1][0] != runs[2][0]  # no-ops: 8 frames for seed 7, 28 for seed 8


def test_atari_time_limit_is_a_truncation():
    assert inspect.signature(atari_from_seeds).parameters["max_frames"].default == 108_000
    assert inspect.signature(AtariEnv).parameters["max_frames"].default == 108_000
    # 102 frames, not a multiple of 4: a short last step.
    env = atari_from_seeds("pong", sub_seeds(0, 1), max_frames=102)
    env.reset()
    noops = env.envs[0].frame_number  # one frame per no-op
    steps = 0
    while True:
        ts = env.step(np.array([0]))
        steps += 1
        if ts.is_last[0]:
            break
        assert env.envs[0].frame_number < 102
    assert env.envs[0].frame_number == 102 and not ts.is_terminal[0]
    assert steps == -(-(102 - noops) // 4)  # ceil
    ts = env.step(np.array([0]))  # automatic reset
    assert ts.is_first[0] and not ts.is_last[0] and ts.reward[0] == 0
    assert env.envs[0].frame_number <= 30


def test_atari_life_loss_is_not_the_end():
    # Breakout with FIRE held: every served ball is missed; 5 lives go one after the other.
    env = make_env("atari:breakout", 1, seed=0)
    env.reset()
    lives = [env.envs[0].lives]
    for _ in range(1000):
        ts = env.step(np.array([1]))
        if ts.is_last[0]:
            break
        assert not ts.is_terminal[0]
        lives.append(env.envs[0].lives)
    assert ts.is_last[0] and ts.is_terminal[0]  # the game over is a real termination
    assert lives[0] == 5 and min(lives) == 1 and sorted(set(lives)) == [1, 2, 3, 4, 5]
    ts = env.step(np.array([1]))  # automatic reset: a new game with all lives
    assert ts.is_first[0] and ts.reward[0] == 0 and not ts.is_terminal[0]
    assert env.envs[0].lives == 5


@pytest.mark.parametrize("game", ATARI100K_GAMES)
def test_atari100k_game_loads(game):
    env = make_env(f"atari:{game}", 1, seed=0)
    assert_pixels(env.reset(), 1)
    ts = env.step(np.array([env.action_spec.dim - 1]))
    assert_pixels(ts, 1)
    assert not ts.is_first[0]
    env.close()


def test_atari100k_scores():
    assert len(ATARI100K_GAMES) == 26 and "james_bond" in ATARI100K_GAMES
    assert ATARI100K_SCORES["pong"] == (-21, 15)
    assert human_normalized_score("pong", 15) == pytest.approx(1.0)
    assert human_normalized_score("pong", -21) == pytest.approx(0.0)
    assert human_normalized_score("breakout", 16) == pytest.approx(0.5)  # (16 - 2) / (30 - 2)
    assert human_normalized_score("jamesbond", 29) == 0.0
    with pytest.raises(ValueError, match="space_invaders"):
        human_normalized_score("space_invaders", 0)
    assert has_reference_scores("jamesbond") and not has_reference_scores("space_invaders")


def test_score_entry_of_a_game_outside_atari100k():
    """Any ALE game trains; only the 26 with reference scores get a human-normalised score."""
    assert "human_normalized" not in score_entry("atari:space_invaders", [10.0, 20.0])
    entry = score_entry("atari:jamesbond", [29.0, 29.0])
    assert entry["human_normalized"] == 0.0 and entry["return_mean"] == 29.0
    assert "human_normalized" not in score_entry("builtin:catch", [1.0])


# ------------------------------------------------------------------------------------------ DMC


def test_dmc_format_and_action_repeat():
    # Importing twister_jax.envs (above) has set MUJOCO_GL before this first dm_control import.
    from dm_control import suite

    env = make_env("dmc:walker_run", num_envs=2, seed=3)
    assert not env.action_spec.discrete and env.action_spec.dim == 6
    ts = env.reset()
    assert_pixels(ts, 2)
    assert ts.is_first.all() and (ts.reward == 0).all()
    assert ts.obs.std() > 0

    # One wrapped step = 2 control steps of the raw task with the same seed, rewards summed.
    sub = env.envs[0]
    raw = suite.load(
        "walker", "run", task_kwargs={"random": sub_seed(3, 0), "time_limit": float("inf")}
    )
    raw.reset()
    np.testing.assert_array_equal(raw.physics.data.qpos, sub.env.physics.data.qpos)
    rng = np.random.default_rng(0)
    for _ in range(3):
        action = rng.uniform(-1.5, 1.5, (2, 6)).astype(np.float32)  # clipped to [-1, 1]
        ts = env.step(action)
        expected = sum(raw.step(np.clip(action[0], -1, 1)).reward for _ in range(2))
        assert ts.reward[0] == pytest.approx(expected, rel=1e-6)
        np.testing.assert_allclose(raw.physics.data.qpos, sub.env.physics.data.qpos, atol=1e-5)
    assert sub.frames == 6
    assert sub.env.physics.data.time == pytest.approx(6 * raw.control_timestep())
    assert_pixels(ts, 2)


def sub_seed(seed: int, i: int) -> int:
    return sub_seeds(seed, i + 1)[i]


def test_dmc_time_limit():
    from twister_jax.envs.dmc import DMCEnv

    assert inspect.signature(DMCEnv).parameters["max_frames"].default == 1000
    env = make_env("dmc:cartpole_swingup", num_envs=1, seed=0)
    assert env.envs[0].camera == 0
    env.reset()
    action = np.zeros((1, 1), np.float32)
    for step in range(1, 501):
        ts = env.step(action)
        assert ts.is_last[0] == (step == 500) and not ts.is_terminal[0]
    assert env.envs[0].frames == 1000
    ts = env.step(action)  # automatic reset
    assert ts.is_first[0] and ts.reward[0] == 0 and not ts.is_last[0]
    assert_pixels(ts, 1)


def test_dmc_names():
    from twister_jax.envs.dmc import CAMERAS, parse_task

    assert parse_task("ball_in_cup_catch") == ("ball_in_cup", "catch")
    assert parse_task("walker_run") == ("walker", "run")
    assert CAMERAS["quadruped"] == 2
    env = make_env("dmc:quadruped_walk", 1, seed=0)
    assert env.envs[0].camera == 2 and env.action_spec == (False, 12)
    assert_pixels(env.reset(), 1)


# ---------------------------------------------------------------------------------------- Catch


def locate(obs: np.ndarray) -> tuple[tuple[int, int], int]:
    """(ball row, ball column) and paddle column, read from the pixels of one observation."""
    grid = obs[:: catch_lib.CELL, :: catch_lib.CELL]  # (4, 4, 3): one pixel per cell
    ball = np.argwhere((grid == catch_lib.BALL_COLOUR).all(-1))
    paddle = np.argwhere((grid == catch_lib.PADDLE_COLOUR).all(-1))
    paddle_col = int(paddle[0, 1]) if len(paddle) else int(ball[0, 1])  # under the ball
    return (int(ball[0, 0]), int(ball[0, 1])), paddle_col


def test_catch_rendering():
    img = catch_lib.render(ball_row=1, ball_col=3, paddle_col=1)
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
    ball, paddle = img[16:32, 48:64], img[48:64, 16:32]  # row 1 col 3, row 3 col 1; 16 px a cell
    np.testing.assert_array_equal(ball, np.broadcast_to(catch_lib.BALL_COLOUR, (16, 16, 3)))
    np.testing.assert_array_equal(paddle, np.broadcast_to(catch_lib.PADDLE_COLOUR, (16, 16, 3)))
    assert (img.reshape(-1, 3).any(-1)).sum() == 2 * 256  # two blocks, black elsewhere
    assert locate(img) == ((1, 3), 1)


def test_catch_rewards_and_auto_reset():
    env = make_env("builtin:catch", 1, seed=0)
    assert env.action_spec == (True, 3)
    ts = env.reset()
    (row, col), paddle = locate(ts.obs[0])
    assert row == 0
    rewards = []
    for step in range(1, 4):
        ts = env.step(np.array([0]))  # always left
        rewards.append(ts.reward[0])
        assert locate(ts.obs[0])[0] == (step, col)
        if step < 3:
            assert locate(ts.obs[0])[1] == max(paddle - step, 0)
        assert ts.is_last[0] == ts.is_terminal[0] == (step == 3)
    assert rewards[:-1] == [0] * 2
    assert rewards[-1] == (1.0 if col == 0 else -1.0)  # the paddle ends in column 0
    ts = env.step(np.array([2]))
    assert ts.is_first[0] and ts.reward[0] == 0 and locate(ts.obs[0])[0][0] == 0


def test_catch_random_policy_return():
    # 10,000 episodes: the standard error of the mean return is about 0.0087; 4 of them allowed.
    env = make_env("builtin:catch", 100, seed=1)
    env.reset()
    rng = np.random.default_rng(0)
    total, episodes = 0.0, 0
    while episodes < 10_000:
        ts = env.step(rng.integers(0, 3, 100))
        total += ts.reward.sum()
        episodes += ts.is_last.sum()
    assert abs(total / episodes - catch_lib.RANDOM_POLICY_RETURN) < 0.035


def test_catch_scripted_policy_always_catches():
    env = make_env("builtin:catch", 8, seed=2)
    ts = env.reset()
    returns = []
    for _ in range(4 * 60):
        located = [locate(o) for o in ts.obs]
        actions = np.array([1 + np.sign(ball[1] - paddle) for ball, paddle in located])
        ts = env.step(actions.astype(np.int64))
        returns += ts.reward[ts.is_last].tolist()
    assert len(returns) >= 200 and all(r == 1.0 for r in returns)


def test_catch_seeded():
    a, b = make_env("builtin:catch", 2, seed=5), make_env("builtin:catch", 2, seed=5)
    np.testing.assert_array_equal(a.reset().obs, b.reset().obs)


# ------------------------------------------------------------------------------ names and checks


@pytest.mark.parametrize(
    ("name", "bad", "choice"),
    [
        ("pong", "pong", "atari"),
        ("gym:cartpole", "gym:cartpole", "builtin"),
        ("atari:pongg", "pongg", "ms_pacman"),
        ("dmc:walker_runn", "walker_runn", "cartpole_swingup"),
        ("builtin:snake", "snake", "catch"),
    ],
)
def test_bad_names(name, bad, choice):
    with pytest.raises(ValueError) as info:
        make_env(name, 1, seed=0)
    message = str(info.value)
    assert repr(bad) in message and choice in message and "\n" not in message


def test_families_and_action_checks():
    assert ENV_FAMILIES == ("atari", "dmc", "builtin")
    env = make_env("builtin:catch", 2, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0, 0]))
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.array([0]))
    with pytest.raises(ValueError, match="lie in"):
        env.step(np.array([0, 3]))
