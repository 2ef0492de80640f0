"""Configuration: small frozen dataclasses, one per component, and named presets.

The defaults are the paper's Atari 100k setting (Table "TWISTER hyper-parameters" and the
original code's choices where the paper is silent). `PRESETS` holds the named variants:
`atari100k`, `dmc` and `debug` (a small model for CPU runs and tests). Derived sizes are
properties; a config is never mutated, `dataclasses.replace` gives a new one.
"""

from __future__ import annotations

import dataclasses
from typing import Literal


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes of every network."""

    num_latents: int = 32
    """Number of categorical latent variables in z_t."""
    num_classes: int = 32
    """Classes per categorical latent."""
    unimix: float = 0.01
    """Uniform mixture in the latent, prior and discrete-actor probabilities."""
    image_size: int = 64
    """Height and width of the (square) RGB observations."""
    encoder_channels: tuple[int, ...] = (32, 64, 128, 256)
    """Channels of the strided convolutions (kernel 4, stride 2); the decoder mirrors them."""
    width: int = 512
    """Transformer width (model dimension) and action-mixer width."""
    num_blocks: int = 4
    """Transformer blocks."""
    num_heads: int = 8
    """Attention heads."""
    ff_dim: int = 1024
    """Feed-forward hidden size of each block."""
    dropout: float = 0.1
    """Dropout on attention weights, attention output and feed-forward output (world-model pass
    only; imagination and acting run without it)."""
    context: int = 8
    """Previous tokens each query attends to (plus itself)."""
    mlp_units: int = 512
    """Hidden size of the reward, continue, actor and critic MLPs."""
    mlp_layers: int = 2
    """Hidden layers of the reward, continue, actor and critic MLPs."""
    num_bins: int = 255
    """Two-hot bins of the reward and critic heads, linspace(-20, 20) in symlog space."""
    cpc_steps: int = 10
    """K: AC-CPC heads, k = 0..K-1."""
    cpc_units: int = 512
    """Width of the AC-CPC predictor and representation MLPs."""
    ln_eps: float = 1e-3
    """LayerNorm epsilon of the convolutional and MLP layers."""
    transformer_ln_eps: float = 1e-6
    """LayerNorm epsilon inside the Transformer blocks."""
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    """Dtype of activations and matmuls; parameters and losses stay float32."""

    @property
    def latent_dim(self) -> int:
        """Width of a flattened z_t."""
        return self.num_latents * self.num_classes

    @property
    def feat_dim(self) -> int:
        """Width of the model state s_t = [z_t, h_t]."""
        return self.latent_dim + self.width


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """World-model loss scales and the AC-CPC options."""

    reward_scale: float = 1.0
    """Weight of the reward two-hot loss."""
    continue_scale: float = 1.0
    """Weight of the continue binary cross-entropy."""
    reconstruction_scale: float = 1.0
    """Weight of the pixel squared error (summed over pixels)."""
    dyn_scale: float = 0.5
    """beta_dyn: weight of KL(sg(post) || prior)."""
    rep_scale: float = 0.1
    """beta_rep: weight of KL(post || sg(prior))."""
    free_nats: float = 1.0
    """Each KL term is clipped below at this value, per (b, t)."""
    cpc_scale: float = 1.0
    """Weight of the AC-CPC loss (0 disables AC-CPC entirely)."""
    cpc_weighting: Literal["geometric", "uniform"] = "geometric"
    """Weighting of the K InfoNCE terms: the original code's 0.75^k normalised ("geometric"), or
    the paper's equation, a uniform 1/K ("uniform")."""
    cpc_decay: float = 0.75
    """Decay of the geometric weighting."""
    cpc_actions: bool = True
    """Condition the AC-CPC predictors on the future actions (False is the paper's ablation)."""
    augment: bool = True
    """Random resized crop of the AC-CPC target views (False is the paper's ablation)."""
    crop_scale: tuple[float, float] = (0.25, 1.0)
    """Area fraction range of the random resized crop."""
    crop_ratio: tuple[float, float] = (3 / 4, 4 / 3)
    """Aspect-ratio range of the random resized crop."""


@dataclasses.dataclass(frozen=True)
class ActorCriticConfig:
    """Imagination and behaviour learning (DreamerV3 rules)."""

    horizon: int = 15
    """H: imagined steps from each posterior state."""
    gamma: float = 0.997
    """Discount."""
    lambda_: float = 0.95
    """lambda of the lambda-returns."""
    entropy_scale: float = 3e-4
    """eta: actor entropy bonus."""
    return_norm_decay: float = 0.99
    """EMA decay of the P95 - P5 return range."""
    return_norm_low: float = 5.0
    """Lower percentile of the return range."""
    return_norm_high: float = 95.0
    """Upper percentile of the return range."""
    slow_critic_rate: float = 0.02
    """Mixing rate of the slow critic EMA per update."""
    slow_critic_reg: float = 1.0
    """Weight of the critic's cross-entropy to the slow critic's output."""
    unroll: int = 1
    """Imagination steps unrolled per iteration of its scan (speed against compile time)."""


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """The three Adam optimisers (constant learning rate, no weight decay)."""

    wm_lr: float = 1e-4
    wm_eps: float = 1e-8
    wm_clip: float = 1000.0
    actor_lr: float = 3e-5
    actor_eps: float = 1e-5
    actor_clip: float = 100.0
    critic_lr: float = 3e-5
    critic_eps: float = 1e-5
    critic_clip: float = 100.0


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Everything the jitted learning and acting steps depend on."""

    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    ac: ActorCriticConfig = dataclasses.field(default_factory=ActorCriticConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    batch_size: int = 16
    """B: replay windows per update."""
    seq_len: int = 64
    """T: length of each replay window."""


def debug_agent() -> AgentConfig:
    """A small agent for CPU tests and quick runs; same structure, shrunk sizes."""
    model = ModelConfig(
        num_latents=8,
        num_classes=8,
        encoder_channels=(8, 16, 32, 32),
        width=64,
        num_blocks=2,
        num_heads=2,
        ff_dim=128,
        context=8,
        mlp_units=64,
        mlp_layers=2,
        cpc_steps=6,
        cpc_units=64,
    )
    return AgentConfig(
        model=model,
        ac=ActorCriticConfig(horizon=8),
        # A small model on short runs learns faster with larger steps.
        optim=OptimConfig(wm_lr=6e-4, actor_lr=3e-4, critic_lr=3e-4),
        batch_size=8,
        seq_len=16,
    )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A training run: the environment, the budget, the schedule and the agent."""

    env: str = "atari:pong"
    """Environment as family:task: atari:<game>, dmc:<domain>_<task> or builtin:catch."""
    preset: Literal["atari100k", "dmc", "debug"] = "atari100k"
    """Named defaults: atari100k, dmc or debug (chosen from the env family unless given)."""
    steps: int = 100_000
    """Agent steps: policy decisions summed over the training envs (4 frames each on Atari)."""
    seed: int = 0
    """Seed of parameters, environments, replay sampling and every PRNG key."""
    logdir: str = ""
    """Run directory (default: logs/<env>-<preset>-seed<seed>); an existing one is resumed."""
    num_envs: int = 1
    """Training environments stepped in lockstep."""
    updates_per_step: float = 1.0
    """Train ratio: updates per agent step (Atari 1; DMC 0.5, i.e. 2 updates per step of 4 envs)."""
    prefill: int = 6400
    """Agent steps of uniform random actions before the first update (100 windows of 64); at
    least agent.seq_len per training env, so that every env's replay stream holds a window."""
    replay_capacity: int = 1_000_000
    """Replay capacity in agent steps, over all training envs."""
    eval_every: int = 10_000
    """Agent steps between periodic greedy evaluations (0: none); at the last step only the
    final evaluation runs."""
    eval_episodes: int = 8
    """Episodes of each periodic evaluation."""
    final_eval_episodes: int = 100
    """Episodes of the final evaluation (the protocol: Atari 100, DMC 10)."""
    eval_envs: int = 16
    """Evaluation environments run in parallel."""
    env_workers: int = 0
    """Worker processes that step the evaluation envs, and the training envs when num_envs > 1
    (at most one per env; 0: the main process steps them one after the other). Results do not
    depend on it, so a run may be resumed with another value."""
    checkpoint_every: int = 10_000
    """Agent steps between checkpoints (one is always written at the end)."""
    log_every: int = 250
    """Updates between metric fetches from the device (with one at each checkpoint, the only host
    syncs of training)."""
    save_replay: bool = True
    """Save the replay with each checkpoint, so that a resumed run goes on training on the data
    gathered until then (without it, the replay is refilled from scratch). Either way a resumed
    run's envs start new episodes, seeded from the seed and the step it resumes at."""
    video: bool = True
    """Write a GIF of one evaluation episode and an image of open-loop predictions."""
    compile_cache: str = "~/.cache/twister_jax/xla"
    """Persistent XLA compilation cache, so that a rerun or a resume does not compile its steps
    again ('' disables it; JAX_COMPILATION_CACHE_DIR, when set, takes precedence)."""
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    """The learning agent."""


def gpu_agent() -> AgentConfig:
    """The paper's agent with bfloat16 compute (float32 parameters, losses and optimiser states):
    twice as fast on an H100 as float32, its losses within 2% (+0.03 nats) of float32's (see
    tests/test_precision.py and experiments/README.md); and the imagination's scan unrolled over
    the whole horizon, 15% less time per actor-critic step on an H100 (on a CPU unrolling does
    not pay, so the default config keeps the loop)."""
    ac = ActorCriticConfig()
    return AgentConfig(model=ModelConfig(compute_dtype="bfloat16"),
                       ac=dataclasses.replace(ac, unroll=ac.horizon))


def atari100k(env: str = "atari:pong") -> TrainConfig:
    """The paper's Atari 100k setting: 100k agent steps, 1 env, 1 update per step, 100 eval
    episodes; the 16 eval envs are stepped in 8 worker processes (for a machine of 16 cores)."""
    return TrainConfig(env=env, preset="atari100k", env_workers=8, agent=gpu_agent())


def dmc(env: str = "dmc:walker_run") -> TrainConfig:
    """DMC from pixels: 1M frames = 500k agent steps over 4 envs, 2 updates per env step; the 4
    training envs are stepped in 4 worker processes (one each) and the 10 eval envs in 8 more."""
    return TrainConfig(env=env, preset="dmc", steps=500_000, num_envs=4, updates_per_step=0.5,
                       eval_every=50_000, eval_episodes=10, final_eval_episodes=10,
                       eval_envs=10, env_workers=8, checkpoint_every=50_000, agent=gpu_agent())


def debug(env: str = "builtin:catch") -> TrainConfig:
    """A few minutes on 2 CPU cores: the debug agent, 1 update per agent step on batches of
    4 x 8 (on a CPU more updates beat bigger batches; catch episodes last 3 steps), 1,800 steps.
    On builtin:catch the greedy return goes from the random policy's -0.5 to +1 (seeds 0 to 3,
    experiments/results/catch-debug-cpu-2026-12-20.json; at 1,200 steps they were at +0.375 to
    +0.875, seed 0 below the tests' bar of +0.5)."""
    dmc_like = env.startswith("dmc:")
    return TrainConfig(env=env, preset="debug", steps=1_800, num_envs=4 if dmc_like else 1,
                       updates_per_step=0.25 if dmc_like else 1.0, prefill=256,
                       replay_capacity=100_000,
                       eval_every=300, eval_episodes=16, final_eval_episodes=64,
                       eval_envs=16, checkpoint_every=600, log_every=25,
                       agent=dataclasses.replace(debug_agent(), batch_size=4, seq_len=8))


PRESETS = {"atari100k": atari100k, "dmc": dmc, "debug": debug}
DEFAULT_PRESET = {"atari": "atari100k", "dmc": "dmc", "builtin": "debug"}
