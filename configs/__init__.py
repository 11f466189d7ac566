"""The shipped configs, one `get_config()` per file: `tacmae experiment --config default`.

This folder is also the package `tacmae_jax.configs` (tacmae_jax/configs links here), so a
wheel carries these files; `tacmae_jax.config.load_config("tiny")` finds them by name.
"""
