"""tacmae_jax: tactile representation learning with masked autoencoders, in JAX/Flax."""

from tacmae_jax.config import Config, load_config
from tacmae_jax.errors import TacMAEError

__version__ = "0.1.0"

__all__ = ["Config", "TacMAEError", "load_config", "__version__"]
