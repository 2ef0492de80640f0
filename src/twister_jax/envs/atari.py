"""Atari through the Arcade Learning Environment, with the Atari 100k protocol of the paper.

  observation      64x64 RGB uint8, area resize of the 210x160 screen, no frame stack
  action repeat    4 emulator frames per agent step, rewards summed, observation = pixel-wise
                   max over the last 2 frames
  reset            0 to 30 (uniform) random no-op frames after each emulator reset
  sticky actions   none (repeat_action_probability = 0)
  actions          the game's minimal action set
  life loss        neither terminal nor the end of an episode
  rewards          not clipped
  episode limit    108,000 emulator frames (27,000 agent steps), no-ops included: a truncation

The emulator is driven through `ale_py.ALEInterface` directly, so that every frame is accounted
for. Game names are snake_case ALE ROM ids (`pong`, `ms_pacman`, `james_bond`, ...).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from ale_py import Action, ALEInterface, LoggerMode, roms

from twister_jax.envs.base import OBS_SHAPE, ActionSpec, LoopVecEnv, StepResult

ALEInterface.setLoggerMode(LoggerMode.Error)

ACTION_REPEAT = 4
NOOP_MAX = 30
MAX_FRAMES = 108_000


class ReferenceScores(NamedTuple):
    random: float
    human: float


# Random and Human columns of the paper's Atari 100k table (table `results_atari100k`).
ATARI100K_SCORES: dict[str, ReferenceScores] = {
    "alien": ReferenceScores(228, 7128),
    "amidar": ReferenceScores(6, 1720),
    "assault": ReferenceScores(222, 742),
    "asterix": ReferenceScores(210, 8503),
    "bank_heist": ReferenceScores(14, 753),
    "battle_zone": ReferenceScores(2360, 37188),
    "boxing": ReferenceScores(0, 12),
    "breakout": ReferenceScores(2, 30),
    "chopper_command": ReferenceScores(811, 7388),
    "crazy_climber": ReferenceScores(10780, 35829),
    "demon_attack": ReferenceScores(152, 1971),
    "freeway": ReferenceScores(0, 30),
    "frostbite": ReferenceScores(65, 4335),
    "gopher": ReferenceScores(258, 2412),
    "hero": ReferenceScores(1027, 30826),
    "james_bond": ReferenceScores(29, 303),
    "kangaroo": ReferenceScores(52, 3035),
    "krull": ReferenceScores(1598, 2666),
    "kung_fu_master": ReferenceScores(258, 22736),
    "ms_pacman": ReferenceScores(307, 6952),
    "pong": ReferenceScores(-21, 15),
    "private_eye": ReferenceScores(25, 69571),
    "qbert": ReferenceScores(164, 13455),
    "road_runner": ReferenceScores(12, 7845),
    "seaquest": ReferenceScores(68, 42055),
    "up_n_down": ReferenceScores(533, 11693),
}
ATARI100K_GAMES: tuple[str, ...] = tuple(ATARI100K_SCORES)

# Our snake_case names that differ from ALE's ROM ids.
_ROM_IDS = {"james_bond": "jamesbond"}
_ALIASES = {rom: name for name, rom in _ROM_IDS.items()}


def atari_games() -> tuple[str, ...]:
    """Every game name accepted: the ALE ROMs, with the snake_case spellings of `_ROM_IDS`."""
    return tuple(sorted(_ALIASES.get(rom, rom) for rom in roms.get_all_rom_ids()))


def canonical_game(game: str) -> str:
    """The canonical name of a game (`jamesbond` -> `james_bond`); ValueError if unknown."""
    name = _ALIASES.get(game, game)
    if _ROM_IDS.get(name, name) not in roms.get_all_rom_ids():
        raise ValueError(
            f"unknown Atari game {game!r}; the Atari 100k games are: "
            f"{', '.join(ATARI100K_GAMES)} (any other ALE ROM id also works, "
            f"{len(roms.get_all_rom_ids())} in all)"
        )
    return name


def has_reference_scores(game: str) -> bool:
    """Whether `game` (or its alias) is one of the Atari 100k games with random and human scores."""
    return _ALIASES.get(game, game) in ATARI100K_SCORES


def human_normalized_score(game: str, score: float) -> float:
    """(score - random) / (human - random), with the reference scores of the paper's table."""
    if not has_reference_scores(game):
        raise ValueError(
            f"no reference scores for {game!r}; choose one of: {', '.join(ATARI100K_GAMES)}"
        )
    ref = ATARI100K_SCORES[_ALIASES.get(game, game)]
    return (score - ref.random) / (ref.human - ref.random)


@functools.lru_cache(maxsize=8)
def _area_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Input indices and weights (both (K, n_out)) of an area resize along one axis.

    Output cell a covers [a s, (a + 1) s) in input pixels (s = n_in / n_out); input pixel i gets
    the weight |[i, i + 1) overlap cell a| / s. A cell overlaps at most K = ceil(s) + 1 pixels.
    """
    edges = np.linspace(0.0, n_in, n_out + 1)
    pixels = np.arange(n_in)
    overlap = np.minimum(edges[1:, None], pixels + 1) - np.maximum(edges[:-1, None], pixels)
    weights = np.clip(overlap, 0.0, None) / (n_in / n_out)  # (n_out, n_in), rows sum to 1
    k = int((weights > 0).sum(1).max())
    taps = (weights > 0).argmax(1)[None] + np.arange(k)[:, None]  # (K, n_out)
    idx = np.minimum(taps, n_in - 1)
    w = np.where(taps < n_in, np.take_along_axis(weights, idx.T, 1).T, 0.0)
    return idx, w.astype(np.float32)


def area_resize(frame: np.ndarray, size: tuple[int, int] = OBS_SHAPE[:2]) -> np.ndarray:
    """Area resize (the overlap-weighted mean, as OpenCV's INTER_AREA): (H, W, C) -> (*size, C)."""
    x = frame.astype(np.float32)
    for axis, n_out in enumerate(size):  # rows, then columns
        idx, w = _area_taps(x.shape[axis], n_out)
        shape = (-1, 1, 1) if axis == 0 else (-1, 1)
        x = sum(np.take(x, idx[j], axis=axis) * w[j].reshape(shape) for j in range(len(idx)))
    return np.rint(x).astype(np.uint8)


class AtariEnv:
    """One ALE game with the Atari 100k protocol; see the module docstring."""

    def __init__(
        self,
        game: str,
        seed: int,
        max_frames: int = MAX_FRAMES,
        noop_max: int = NOOP_MAX,
        action_repeat: int = ACTION_REPEAT,
    ):
        self.game = canonical_game(game)
        self.max_frames = max_frames
        self.noop_max = noop_max
        self.action_repeat = action_repeat
        np_seed, ale_seed = np.random.SeedSequence(seed).generate_state(2)
        self._rng = np.random.default_rng(int(np_seed))
        self.ale = ALEInterface()
        self.ale.setInt("random_seed", int(ale_seed) & 0x7FFFFFFF)
        self.ale.setFloat("repeat_action_probability", 0.0)
        self.ale.setInt("frame_skip", 1)
        self.ale.setInt("max_num_frames_per_episode", 0)  # the limit is enforced here
        self.ale.loadROM(roms.get_rom_path(_ROM_IDS.get(self.game, self.game)))
        self.actions: list[Action] = list(self.ale.getMinimalActionSet())
        h, w = self.ale.getScreenDims()
        self._frames = np.zeros((2, h, w, 3), np.uint8)  # the last two emulated screens
        self._slot = 0

    @property
    def num_actions(self) -> int:
        return len(self.actions)

    @property
    def lives(self) -> int:
        return self.ale.lives()

    @property
    def frame_number(self) -> int:
        """Emulator frames since the start of the episode (no-ops included)."""
        return self.ale.getEpisodeFrameNumber()

    def reset(self) -> np.ndarray:
        while True:
            self.ale.reset_game()
            for _ in range(self._rng.integers(0, self.noop_max + 1)):
                self.ale.act(Action.NOOP)
                if self.ale.game_over(with_truncation=False):
                    break
            if not self.ale.game_over(with_truncation=False):
                break
        self.ale.getScreenRGB(self._frames[0])
        self._frames[1] = self._frames[0]
        return area_resize(self._frames[0])

    def step(self, action: int) -> StepResult:
        ale_action = self.actions[int(action)]
        reward = 0.0
        terminal = False
        for _ in range(self.action_repeat):
            reward += self.ale.act(ale_action)
            self._slot ^= 1
            self.ale.getScreenRGB(self._frames[self._slot])
            terminal = self.ale.game_over(with_truncation=False)
            if terminal or self.frame_number >= self.max_frames:
                break
        truncated = not terminal and self.frame_number >= self.max_frames
        obs = area_resize(np.maximum(self._frames[0], self._frames[1]))
        return StepResult(obs, reward, terminal, truncated)

    def close(self) -> None:
        self.ale = None


def atari_from_seeds(game: str, seeds: Sequence[int], max_frames: int = MAX_FRAMES) -> LoopVecEnv:
    """One copy of the game per seed; discrete actions (the minimal set)."""
    envs = [AtariEnv(game, s, max_frames) for s in seeds]
    return LoopVecEnv(envs, ActionSpec(discrete=True, dim=envs[0].num_actions))
