"""twister_jax: TWISTER, the Transformer world model with action-conditioned CPC, in JAX/Flax.

`twister_jax.losses` holds the public loss and return functions (pure, jit/vmap/grad-safe);
`twister_jax.agent.make_agent` builds the jitted training and acting steps.
"""

__version__ = "0.1.0"
