"""The TacMAE model and its variants over one params pytree.

`params = {"encoder": ..., "decoder": ..., "head": ...}` (the MAE variant has no head, the
ViT variant no decoder). Each part is its own Flax module with its own subtree, so the
encoder alone can be exported, restored and used downstream on all patches.

    model = TacMAE.from_config(cfg.model, image_shape=(64, 64, 3), num_classes=20)
    params = model.init(jax.random.key(0))
    latents = model.encode(params["encoder"], images)           # [B, N, dim], no masking
    logits = model.classify(params["head"], latents)             # [B, num_classes]
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Mapping
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
import numpy as np

from tacmae_jax.config import ModelConfig, at_defaults
from tacmae_jax.errors import TacMAEError
from tacmae_jax.hardware import resolve_compute_dtype
from tacmae_jax.models.vit import MASK_TOKEN_INIT, Decoder, Encoder, Head, masked_mean
from tacmae_jax.patches import (
    batch_masking,
    check_key,
    checked_ratio,
    grid_shape,
    num_kept,
    patchify,
    unpatchify,
    whole,
)

Params = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class TacMAE:
    """Static description of a model (hashable: usable as a jit static argument)."""

    cfg: ModelConfig
    image_shape: tuple[int, int, int]  # (H, W, C)
    num_classes: int

    @classmethod
    def from_config(
        cls, cfg: ModelConfig, image_shape: tuple[int, int, int], num_classes: int
    ) -> TacMAE:
        if not isinstance(cfg, ModelConfig):
            hint = " (pass cfg.model)" if hasattr(cfg, "model") else ""
            raise TacMAEError(
                f"TacMAE.from_config takes a ModelConfig{hint}, got {type(cfg).__name__}"
            )
        if np.ndim(image_shape) != 1 or len(image_shape) != 3:
            raise TacMAEError(f"image_shape {image_shape!r}: expected (H, W, C), each at least 1")
        shape = tuple(whole(s, "image_shape (H, W, C)") for s in image_shape)
        num_classes = whole(num_classes, "num_classes", least=None)
        if num_classes < 1:
            raise TacMAEError(f"num_classes must be at least 1, got {num_classes}")
        grid_shape(shape[:2], cfg.patch_size)  # fail early on a bad size
        return cls(cfg, shape, num_classes)

    # -- geometry ---------------------------------------------------------------------------
    @property
    def grid_hw(self) -> tuple[int, int]:
        return grid_shape(self.image_shape[:2], self.cfg.patch_size)

    @property
    def num_patches(self) -> int:
        gh, gw = self.grid_hw
        return gh * gw

    @property
    def patch_dim(self) -> int:
        return self.cfg.patch_size**2 * self.image_shape[2]

    @property
    def dtype(self) -> jnp.dtype:
        """The compute dtype (`auto`: `hardware.resolve_compute_dtype`)."""
        return jnp.dtype(resolve_compute_dtype(self.cfg.compute_dtype))

    # -- modules ----------------------------------------------------------------------------
    @functools.cached_property
    def encoder(self) -> Encoder:
        c = self.cfg
        return Encoder(
            self.grid_hw, c.enc_dim, c.enc_depth, c.enc_heads, c.mlp_ratio, self.dtype, c.ops
        )

    @functools.cached_property
    def decoder(self) -> Decoder:
        c = self.cfg
        return Decoder(
            self.grid_hw,
            c.dec_dim,
            c.dec_depth,
            c.dec_heads,
            self.patch_dim,
            c.mlp_ratio,
            self.dtype,
            c.ops,
        )

    @functools.cached_property
    def head(self) -> Head:
        c = self.cfg
        return Head(c.head_hidden, self.num_classes, c.head_final_relu, self.dtype, c.ops)

    def init(self, key: jax.Array, rows: tuple[jax.Array, ...] | None = None) -> Params:
        """Fresh float32 params for every part of this variant: the values flax's
        `Module.init` gives (`flax_init`). With `model.param_init = "fast"` a concrete key
        draws them with `host_params` (one small jit, the rest in NumPy), a traced one
        (under a jit or vmap) with `draw_params`, where `rows` (`init_rows`) help as
        arguments of a top-level jit; with "flax" `flax_init` itself does (jitted)."""
        if not hasattr(key, "dtype"):
            raise TacMAEError(
                f"init takes a jax.random key (jax.random.key(0)), got {type(key).__name__}"
            )
        check_key(key, "init: key", "jax.vmap(model.init) draws one set of params per key")
        return _init(self, key, rows)

    # -- apply functions (pure in params; jit them or call under jit) -----------------------
    def patchify(self, images: jax.Array) -> jax.Array:
        """[..., H, W, C] -> [..., N, P*P*C] (works with or without a batch axis)."""
        if not hasattr(images, "ndim"):  # a list of images
            images = jnp.asarray(images)
        if images.ndim < 3:
            raise TacMAEError(f"patchify: images [..., H, W, C], got shape {tuple(images.shape)}")
        lead = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])
        p = patchify(flat, self.cfg.patch_size)
        return p.reshape(*lead, *p.shape[1:])

    def unpatchify(self, patches: jax.Array) -> jax.Array:
        if not hasattr(patches, "ndim"):  # a list of patch arrays
            patches = jnp.asarray(patches)
        if patches.ndim < 2:
            raise TacMAEError(f"unpatchify: patches [..., N, P*P*C], got shape {patches.shape}")
        lead = patches.shape[:-2]
        flat = patches.reshape(-1, *patches.shape[-2:])
        img = unpatchify(flat, self.cfg.patch_size, self.image_shape)
        return img.reshape(*lead, *img.shape[1:])

    def encode(
        self,
        enc_params: Params,
        images: jax.Array,
        ids_keep: jax.Array | None = None,
        keep: jax.Array | None = None,
    ) -> jax.Array:
        """Images [..., H, W, C] (visible patches `ids_keep` [..., K], or all) -> [..., K, dim].

        `keep` [..., N] bool instead gives a per-sample visible set of any size: the output is
        [..., N, dim], valid where `keep` is True (pool it with `keep`)."""
        self._check_images(images)
        x = (images - self.cfg.pixel_mean) / self.cfg.pixel_std  # standardised encoder input
        return self.encoder.apply({"params": enc_params}, self.patchify(x), ids_keep, keep)

    def decode(self, dec_params: Params, latents: jax.Array, ids_restore: jax.Array) -> jax.Array:
        """Latents [..., K, dim] + `ids_restore` [..., N] -> predicted patches [..., N, P*P*C]."""
        return self.decoder.apply({"params": dec_params}, latents, ids_restore)

    def classify(
        self, head_params: Params, latents: jax.Array, keep: jax.Array | None = None
    ) -> jax.Array:
        """Latents [..., K, dim] -> logits [..., num_classes] (mean pool over the latents, or
        over those where `keep` [..., K] is True; two Dense layers)."""
        return self.head.apply({"params": head_params}, latents, keep)

    def features(
        self, enc_params: Params, images: jax.Array, keep: jax.Array | None = None
    ) -> jax.Array:
        """Pooled encoder features, on all patches or the visible set `keep` [..., N]:
        [..., H, W, C] -> [..., dim] (float32)."""
        return masked_mean(self.encode(enc_params, images, keep=keep), keep)

    def _check_images(self, images: jax.Array) -> None:
        if images.ndim < 3 or tuple(images.shape[-3:]) != self.image_shape:
            raise TacMAEError(
                f"images of shape {tuple(images.shape)} do not match the model's image shape "
                f"{self.image_shape} (H, W, C)"
            )


# -- init ---------------------------------------------------------------------------------
# Flax draws every parameter with its own key, fold_in(part key, hash of its path), in its own
# threefry loop: XLA:CPU compiles each of those loops and each parameter's output kernel on
# its own, hundreds of them. `draw_params` draws the same values with one vmapped threefry
# for all weight matrices, then cuts each parameter out of it with a kernel that parameters
# of one shape share (measurements in bench/RESULTS.md).

PARTS = ("encoder", "decoder", "head")
_FIRST = {"kernel": 1, "scale": 1, "mask_token": 1, "bias": 2}  # flax's creation order


class ParamSpec(NamedTuple):
    """One parameter: its path in `params`, shape, initialiser name and flax's key hash."""

    path: tuple[str, ...]
    shape: tuple[int, ...]
    init: str  # "kernel" (xavier uniform) | "bias" (zeros) | "scale" (ones) | "mask_token"
    key_hash: int


def _key_hash(suffix: tuple[str | int, ...]) -> int:
    """The uint32 flax folds into a scope's key for `suffix` (flax.core.scope._fold_in_static)."""
    m = hashlib.sha1()
    for x in suffix:
        if flax.config.flax_fix_rng_separator:
            m.update(b"\00")
        m.update(x.encode() if isinstance(x, str) else x.to_bytes((x.bit_length() + 7) // 8, "big"))
    return int.from_bytes(m.digest()[:4], "big")


@functools.cache
def param_specs(model: TacMAE) -> tuple[ParamSpec, ...]:
    """Every parameter of `model` (shapes from `jax.eval_shape` of `flax_init`)."""
    shapes = jax.eval_shape(functools.partial(flax_init, model), jax.random.key(0))

    def walk(tree: dict, path: tuple[str, ...]) -> list[ParamSpec]:
        out = []
        for name, leaf in tree.items():
            if isinstance(leaf, dict):
                out += walk(leaf, (*path, name))
            else:  # a module's k-th parameter gets fold_in(key, hash(module path, k))
                suffix = (*path[1:], _FIRST[name])
                out.append(ParamSpec((*path, name), leaf.shape, name, _key_hash(suffix)))
        return out

    return tuple(walk(shapes, ()))


def init_rows(model: TacMAE) -> tuple[np.ndarray, ...]:
    """0, 1, ... one per weight matrix: pass them to a top-level jit as arguments so that
    XLA cannot fold them into the kernels that cut out each matrix (which then stay shared)."""
    n = sum(s.init == "kernel" for s in param_specs(model))
    return tuple(np.int32(i) for i in range(n))


def _drawn(model: TacMAE) -> tuple[list[ParamSpec], list[ParamSpec]]:
    """The parameters drawn at random: the weight matrices and the tokens, in specs' order."""
    specs = param_specs(model)
    return [s for s in specs if s.init == "kernel"], [s for s in specs if s.init == "mask_token"]


def _param_keys(model: TacMAE, key: jax.Array) -> jax.Array:
    """Each drawn parameter's key (`_drawn` order): fold_in of its part's key (a split of
    `key`) and flax's hash of its path, as flax derives it; one vmapped fold_in."""
    mats, tokens = _drawn(model)
    part_keys = jax.random.split(key, len(PARTS))
    return jax.vmap(jax.random.fold_in)(
        part_keys[np.array([PARTS.index(s.path[0]) for s in mats + tokens])],
        np.array([s.key_hash for s in mats + tokens], np.uint32),
    )


def _draws(model: TacMAE, keys: jax.Array) -> tuple[jax.Array, dict[tuple[str, ...], jax.Array]]:
    """The random part of `flax_init`, from `_param_keys`: each weight matrix's uniform draws
    in [-1, 1), as a prefix of row i of one vmapped `uniform` of the largest size (threefry
    bits depend on the flat index only), and each token's normal draw."""
    mats, tokens = _drawn(model)
    longest = max(int(np.prod(s.shape)) for s in mats)
    draws = jax.vmap(lambda k: jax.random.uniform(k, (longest,), jnp.float32, -1.0))(
        keys[: len(mats)]
    )
    drawn = {
        s.path: MASK_TOKEN_INIT(keys[len(mats) + j], s.shape, jnp.float32)
        for j, s in enumerate(tokens)
    }
    return draws, drawn


@functools.partial(jax.jit, static_argnums=0)
def _draws_of_key_data(model: TacMAE, key_data: jax.Array):
    return _draws(model, jax.random.wrap_key_data(key_data, impl="threefry2x32"))


# Threefry-2x32 (Salmon et al. 2011, 20 rounds), as jax's threefry2x32 primitive computes it:
# `host_params` derives the parameters' keys with it in NumPy, which spares XLA compiling
# the two threefry loops of split and fold_in (about 0.3 s of an init: bench/RESULTS.md).
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry2x32(k1, k2, x1, x2) -> tuple[np.ndarray, np.ndarray]:
    ks = (np.uint32(k1), np.uint32(k2), np.uint32(k1) ^ np.uint32(k2) ^ np.uint32(0x1BD11BDA))
    x = [np.asarray(x1, np.uint32) + ks[0], np.asarray(x2, np.uint32) + ks[1]]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x[0] = x[0] + x[1]
            x[1] = x[0] ^ ((x[1] << np.uint32(r)) | (x[1] >> np.uint32(32 - r)))
        x[0] = x[0] + ks[(i + 1) % 3]
        x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x[0], x[1]


def _host_param_keys(model: TacMAE, key: jax.Array) -> np.ndarray | None:
    """`_param_keys` as uint32 key data [n, 2], computed in NumPy, for one concrete threefry
    key (`_threefry`) with `jax_threefry_partitionable` (split and fold_in are then one
    threefry of the counters (0, i) and (0, data)); None for a key of another shape."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    data = np.asarray(key)
    if data.shape != (2,) or data.dtype != np.uint32:
        return None
    mats, tokens = _drawn(model)
    parts = _threefry2x32(*data, np.zeros(len(PARTS)), np.arange(len(PARTS)))  # split
    which = np.array([PARTS.index(s.path[0]) for s in mats + tokens])
    hashes = np.array([s.key_hash for s in mats + tokens], np.uint32)
    folded = _threefry2x32(parts[0][which], parts[1][which], np.zeros_like(hashes), hashes)
    return np.stack(folded, axis=-1)


def _xavier_scale(shape: tuple[int, ...]) -> np.float32:
    """sqrt(3 * variance), variance = 1 / mean(fan_in, fan_out): uniform [-1, 1) draws times
    this are `nn.initializers.xavier_uniform()`'s (float32, as flax computes it)."""
    fan_in, fan_out = shape
    return np.sqrt(np.float32(3) * np.float32(1.0 / ((fan_in + fan_out) / 2)))


def _assemble(model: TacMAE, value_of) -> Params:
    """The params pytree of `param_specs(model)`, each leaf `value_of(spec, i)` (i: the
    spec's index among the weight matrices, or None)."""
    params: Params = {}
    i = 0
    for spec in param_specs(model):
        value = value_of(spec, i if spec.init == "kernel" else None)
        i += spec.init == "kernel"
        node = params
        for name in spec.path[:-1]:
            node = node.setdefault(name, {})
        node[spec.path[-1]] = value
    return params


def draw_params(model: TacMAE, key: jax.Array, rows: tuple[jax.Array, ...] | None) -> Params:
    """`flax_init`'s values, traced (under a jit of the caller's, or `TacMAE.init`'s under
    vmap): the draws of `_draws`, each weight matrix cut out of them by a kernel that the
    matrices of one shape share (its row `rows[i]` is data where `rows` are arguments of a
    top-level jit) and scaled as `nn.initializers.xavier_uniform()` does."""
    if not (jax.config.jax_threefry_partitionable and _threefry(key)):  # what `_draws` needs
        return flax_init(model, key)
    draws, drawn = _draws(model, _param_keys(model, key))
    rows = rows if rows is not None else tuple(range(len(draws)))

    def value_of(spec: ParamSpec, i: int | None) -> jax.Array:
        if spec.init == "kernel":
            row = jax.lax.dynamic_index_in_dim(draws, rows[i], keepdims=False)
            return row[: int(np.prod(spec.shape))].reshape(spec.shape) * _xavier_scale(spec.shape)
        if spec.init == "mask_token":
            return drawn[spec.path]
        return (jnp.zeros if spec.init == "bias" else jnp.ones)(spec.shape, jnp.float32)

    return _assemble(model, value_of)


def host_params(model: TacMAE, key: jax.Array) -> Params:
    """`draw_params`'s values for a concrete key: the keys derived in NumPy
    (`_host_param_keys`), the draws jitted (`_draws`: two threefry kernels), the cut-outs,
    scales, zeros and ones in NumPy (the same float32 products), the tree put on the device.
    XLA then compiles no kernel per parameter shape and no copy per leaf, which made most of
    `create_state`'s time (bench/RESULTS.md)."""
    if not (jax.config.jax_threefry_partitionable and _threefry(key)):
        return _flax_init_jit(model, key)  # the prefix draws need both
    key_data = _host_param_keys(model, key)
    if key_data is None:
        draws, drawn = _draws_jit(model, key)
    else:
        draws, drawn = _draws_of_key_data(model, key_data)
    draws = np.asarray(draws)

    def value_of(spec: ParamSpec, i: int | None) -> Any:
        if spec.init == "kernel":
            row = draws[i, : int(np.prod(spec.shape))]
            return row.reshape(spec.shape) * _xavier_scale(spec.shape)
        if spec.init == "mask_token":
            return drawn[spec.path]
        return (np.zeros if spec.init == "bias" else np.ones)(spec.shape, np.float32)

    return jax.device_put(_assemble(model, value_of))


@functools.partial(jax.jit, static_argnums=0)
def _draws_jit(model: TacMAE, key: jax.Array):
    return _draws(model, _param_keys(model, key))


def _threefry(key: jax.Array) -> bool:
    """Whether `key` (typed, or raw uint32 data of the default impl) is a threefry key, whose
    bits depend on their flat index only (with `jax_threefry_partitionable`): the property
    the prefix draws of `_draws` need. An rbg key's bits do not have it."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return str(jax.random.key_impl(key)) == "threefry2x32"
    return jax.config.jax_default_prng_impl == "threefry2x32"


def _init(model: TacMAE, key: jax.Array, rows: tuple[jax.Array, ...] | None) -> Params:
    if model.cfg.param_init == "flax":
        return _flax_init_jit(model, key)
    if isinstance(key, jax.core.Tracer):  # both fall back to flax_init where they must
        return _draw_params_jit(model, key, rows)
    try:
        return host_params(model, key)
    except jax.errors.TracerArrayConversionError:  # a concrete key inside someone's trace
        return _draw_params_jit(model, key, rows)


def flax_init(model: TacMAE, key: jax.Array) -> Params:
    """The reference: each part's flax `Module.init` (what `TacMAE.init` reproduces)."""
    k_enc, k_dec, k_head = jax.random.split(key, 3)
    n, k = model.num_patches, model.num_patches
    patches = jnp.zeros((1, n, model.patch_dim), jnp.float32)
    latents = jnp.zeros((1, k, model.cfg.enc_dim), model.dtype)
    params = {"encoder": model.encoder.init(k_enc, patches)["params"]}
    if model.cfg.has_decoder:
        ids = jnp.arange(n)[None]
        params["decoder"] = model.decoder.init(k_dec, latents, ids)["params"]
    if model.cfg.has_head:
        params["head"] = model.head.init(k_head, latents)["params"]
    return params


_flax_init_jit = functools.partial(jax.jit, static_argnums=0)(flax_init)
_draw_params_jit = functools.partial(jax.jit, static_argnums=0)(draw_params)


def _model_images(images: Any, fn: str, batch: bool = False) -> Any:
    """The images a public function was given, as an array (a list is stacked), or a one-line
    error: pixels of an integer type (camera frames) are not the float images in [0, 1] the
    model takes, and would give meaningless outputs without a word."""
    if not hasattr(images, "dtype"):
        images = np.asarray(images)
    if not jnp.issubdtype(images.dtype, jnp.floating):
        raise TacMAEError(
            f"{fn}: images of dtype {images.dtype}; the model takes float images in [0, 1] "
            "(a data set's `arrays(normalize)`; `tacmae_jax.Classifier` takes camera frames)"
        )
    if batch and images.ndim != 4:
        raise TacMAEError(f"{fn}: images of shape {tuple(images.shape)}; expected [B, H, W, C]")
    return images


def _model_keep(keep: Any, model: TacMAE, fn: str, images: Any) -> Any:
    """A visible set `keep` as given (None stays None), or a one-line error: a bool flag per
    patch on the last axis (other shapes ended in a JAX broadcasting error, soft float
    weights in features unlike any visible set's), its leading axes those of `images`
    (or broadcast to them: one set for all)."""
    if keep is None:
        return None
    if not hasattr(keep, "dtype"):
        keep = np.asarray(keep)
    if keep.dtype != bool or keep.ndim == 0 or keep.shape[-1] != model.num_patches:
        raise TacMAEError(
            f"{fn}: keep of shape {tuple(keep.shape)} ({keep.dtype}); expected bool [B, "
            f"{model.num_patches}], one flag per patch (True: visible)"
        )
    try:
        np.broadcast_shapes(tuple(keep.shape[:-1]), tuple(images.shape[:-3]))
    except ValueError:
        raise TacMAEError(
            f"{fn}: keep of shape {tuple(keep.shape)} for images of shape "
            f"{tuple(images.shape)}; expected one visible set per image, "
            f"[{', '.join(map(str, images.shape[:-3]))}, {model.num_patches}]"
        ) from None
    return keep


def check_parts(params: Any, fn: str, need: tuple[str, ...]) -> None:
    """One line for a parameter tree without the parts `fn` reads (`model.init`'s keys)."""
    missing = [p for p in need if not isinstance(params, Mapping) or p not in params]
    if missing:
        have = sorted(params) if isinstance(params, Mapping) else type(params).__name__
        raise TacMAEError(
            f"{fn}: params has no '{missing[0]}' (it holds {have}); pass the whole tree "
            "`model.init` returns, or a run's export with that part"
        )


def leaf_shapes(tree: Any, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], tuple]:
    """{path: shape} of the leaves of a params tree of nested mappings."""
    if not isinstance(tree, Mapping):
        return {path: tuple(np.shape(tree))}
    out: dict = {}
    for name, node in tree.items():
        out.update(leaf_shapes(node, (*path, str(name))))
    return out


def params_mismatch(given: Any, expected: dict[tuple[str, ...], tuple], name: str) -> str | None:
    """What keeps the params tree `given` from being the one whose leaf shapes are `expected`
    ({path: shape}), in words starting with `name`; None where it is that tree."""
    have = leaf_shapes(given)
    where = lambda path: name + "".join(f"[{p!r}]" for p in path)  # noqa: E731
    for path in expected:
        if path not in have:
            return f"{where(path)} is missing"
    for path in have:
        if path not in expected:
            return f"{where(path)} is not a parameter of this model"
    for path, shape in expected.items():
        if have[path] != tuple(shape):
            return f"{where(path)} has shape {have[path]} where this model's has {tuple(shape)}"
    return None


@functools.cache
def _part_shapes(model: TacMAE, part: str) -> dict[tuple[str, ...], tuple]:
    """{path: shape} of the parameters of one part ("encoder", "decoder", "head") of `model`."""
    return {s.path[1:]: s.shape for s in param_specs(model) if s.path[0] == part}


# (model, part, tree layout, leaf shapes) of params already found to fit: a public apply
# function called in a loop walks each layout once (the walk cost 150 us a call of 17 ms)
_FITTING: set = set()


def check_params(model: TacMAE, params: Any, fn: str, parts: tuple[str, ...]) -> None:
    """One line where `params` (the whole tree, or with one part named, that part's subtree)
    is not `model`'s: params of a model of another config (another width, depth, patch size,
    channel count or class count) ended in a Flax error, or a deeper one's extra blocks were
    left unused without a word. Static shapes only: it works on traced params."""
    for part in parts:
        given, name = (
            (params, "enc_params") if parts == ("encoder",) else (params[part], f"params[{part!r}]")
        )
        if not isinstance(given, Mapping):
            raise TacMAEError(
                f"{fn}: {name} is a {type(given).__name__}, not a tree of parameters "
                "(model.init(key) gives them)"
            )
        leaves, layout = jax.tree_util.tree_flatten(given)
        seen = (model, part, layout, tuple(np.shape(x) for x in leaves))
        if seen in _FITTING:
            continue
        problem = params_mismatch(given, _part_shapes(model, part), name)
        if problem:
            raise TacMAEError(
                f"{fn}: {problem}; are these the params of a model of another config? (this "
                f"one: {model.image_shape}, patch {model.cfg.patch_size}, enc_dim "
                f"{model.cfg.enc_dim}, depth {model.cfg.enc_depth}, {model.num_classes} classes)"
            )
        _FITTING.add(seen)


def encode_features(
    model: TacMAE, enc_params: Params, images: Any, keep: jax.Array | None = None
) -> jax.Array:
    """Jitted pooled features on all patches (or the visible set `keep` [B, N]):
    [B, H, W, C] (float, in [0, 1]) -> [B, enc_dim]; takes `params["encoder"]`."""
    if isinstance(enc_params, Mapping) and "encoder" in enc_params:
        raise TacMAEError("encode_features takes the encoder's params, params['encoder']")
    check_params(model, enc_params, "encode_features", ("encoder",))
    images = _model_images(images, "encode_features")
    return _encode_features(
        model, enc_params, images, _model_keep(keep, model, "encode_features", images)
    )


@functools.partial(jax.jit, static_argnums=0)
def _encode_features(model, enc_params, images, keep):
    return model.features(enc_params, images, keep)


def predict_logits(
    model: TacMAE, params: Params, images: Any, keep: jax.Array | None = None
) -> jax.Array:
    """Jitted head logits on all patches (or the visible set `keep` [B, N]; zero-shot use):
    [B, H, W, C] (float, in [0, 1]) -> [B, classes]; takes the encoder's and head's params."""
    check_parts(params, "predict_logits", ("encoder", "head"))
    check_params(model, params, "predict_logits", ("encoder", "head"))
    images = _model_images(images, "predict_logits")
    return _predict_logits(
        model, params, images, _model_keep(keep, model, "predict_logits", images)
    )


@functools.partial(jax.jit, static_argnums=0)
def _predict_logits(model, params, images, keep):
    latents = model.encode(params["encoder"], images, keep=keep)
    return model.classify(params["head"], latents, keep)


# Fields of `ModelConfig` that encoding and classifying never read (training and the decoder):
# `embed` resets them, so the variants and the sweep points of one encoder share its programs.
_TRAINING_ONLY = (
    "variant",
    "dec_dim",
    "dec_depth",
    "dec_heads",
    "mask_ratio",
    "norm_pix_loss",
    "lambda_rec",
    "lambda_ce",
    "param_init",
)


def encoding_twin(model: TacMAE) -> TacMAE:
    """`model` with every training-only field at its default: the same encoder and head, and
    one jit cache entry for all the variants and mask ratios that share them."""
    return dataclasses.replace(model, cfg=at_defaults(model.cfg, _TRAINING_ONLY))


def embed(
    model: TacMAE,
    params: Params,
    images: jax.Array,
    ids_keep: jax.Array | None = None,
    valid: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array | None]:
    """Pooled features and, when `params` holds a head, its logits, from one encoder pass:
    [B, H, W, C] -> (features [B, enc_dim], logits [B, classes] or None). Jitted.

    On all patches, or on the tokens `ids_keep` [B, K] (any K <= N) of which those where
    `valid` [B, K] is True are the visible set (the rest pad a batch of unequal sets to one
    K: they get zero attention weight and are left out of the pool). The logits are the
    head on the pooled features, as `predict_logits` computes them."""
    used = {k: params[k] for k in ("encoder", "head") if k in params}  # one cache entry
    return _embed(encoding_twin(model), used, images, ids_keep, valid)


@functools.partial(jax.jit, static_argnums=0)
def _embed(model, params, images, ids_keep, valid):
    latents = model.encode(params["encoder"], images, ids_keep, valid)
    feats = masked_mean(latents, valid)
    if "head" not in params:
        return feats, None
    return feats, model.classify(params["head"], feats[..., None, :])  # a pool of one: exact


def reconstruct(
    model: TacMAE, params: Params, images: Any, key: jax.Array, mask_ratio: float
) -> tuple[jax.Array, jax.Array]:
    """Masked reconstruction for pictures: returns (pred patches [B, N, P*P*C], mask [B, N]).

    `model.unpatchify(pred)` gives images [B, H, W, C]. Predictions are in target space
    (per-patch normalised when `norm_pix_loss` is on; see
    `losses.unnormalize_pred` to map them back to pixels)."""
    check_parts(params, "reconstruct", ("encoder", "decoder"))
    check_params(model, params, "reconstruct", ("encoder", "decoder"))
    images = _model_images(images, "reconstruct", batch=True)
    check_key(key, "reconstruct: key", "it splits one key into one per image itself")
    mask_ratio = checked_ratio(mask_ratio)  # a float: a static, hashable jit argument
    num_kept(model.num_patches, mask_ratio)  # a bad ratio in one line, before tracing
    return _reconstruct(model, params, images, key, mask_ratio)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _reconstruct(model, params, images, key, mask_ratio):
    keys = jax.random.split(key, images.shape[0])
    m = batch_masking(keys, model.num_patches, mask_ratio)
    latents = model.encode(params["encoder"], images, m.ids_keep)
    pred = model.decode(params["decoder"], latents, m.ids_restore)
    return pred, m.mask


def count_params(params: Params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
