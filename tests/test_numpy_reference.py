"""The whole model against an independent float64 NumPy reference of the MAE recipe.

The reference below is written from the recipe (facebookresearch/mae `models_mae.py`, timm's
`Block` / `Attention` / `Mlp`, and the paper's head; ../shared/docs/REFERENCE.md), not from the
JAX code: its constants (LayerNorm eps 1e-6, the norm_pix variance eps 1e-6 with ddof=1, the
attention scale head_dim ** -0.5, erf GELU) are its own, and it takes only the params tree
(as float64) and the visible set the JAX masking drew. Its order of operations follows the
reference MAE where the JAX model takes a shortcut of the same value: it embeds every patch
and adds the positions before it drops the masked tokens (the JAX encoder gathers first), it
splits qkv the timm way (reshape to [3, heads, head_dim]), and it puts the decoder's latents
back by scattering them to `ids_keep` (the JAX decoder gathers with `ids_restore`).

Deliberate differences of this project from the reference MAE, which the reference follows
(README, bench/torch_reference.py): no cls token (the head mean-pools the visible latents,
as the paper's "global pooling" of the visible patches' latents); the encoder sees
`(image - pixel_mean) / pixel_std` while the reconstruction targets are the image itself;
the head's last ReLU is a switch (`head_final_relu`, off by default); the ViT ablation's
loss is its cross-entropy alone (weight 1).

Compared for each variant (tacmae, mae, vit) and each `model.ops` (tacmae under both: the
ops change only the modules, and tacmae has every one of them), on perturbed params
(no zero bias, no unit LayerNorm scale): the masking's visible set and inverse permutation,
the encoder's latents, the decoder's predictions, the head's logits, the reconstruction loss
with and without norm_pix, the cross-entropy and the total loss of the train step's
`batch_loss`, and `encode_features` on all patches and on the visible set. That the encoder
never reads a masked patch's pixels is tests/test_models.py's
`test_encoder_and_head_ignore_masked_patches` (and, for `keep`, the test after it).
"""

import dataclasses
import functools
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tacmae_jax
from tacmae_jax import losses
from tacmae_jax.models import vit
from tacmae_jax.models.tacmae import TacMAE
from tacmae_jax.patches import batch_masking
from tacmae_jax.train import step as step_lib

B = 3  # images
FLAT = ((0, 0), (2, 1))  # patches 0 and 9 (row, column): almost flat in every image
RTOL, ATOL = 1e-4, 1e-5  # float32 model against a float64 reference

# -- the reference, in float64 NumPy -------------------------------------------------------
LN_EPS = 1e-6  # timm's / MAE's `partial(nn.LayerNorm, eps=1e-6)`
NORM_PIX_EPS = 1e-6  # MAE forward_loss: (target - mean) / (var + 1e-6) ** 0.5, var unbiased
_erf = np.vectorize(math.erf, otypes=[np.float64])


class Tree(dict):
    """A params subtree as float64 arrays that records which leaves the reference read (so
    the test knows the model holds no parameter the recipe has no place for)."""

    def __init__(self, tree: Mapping, seen: set, path: tuple = ()):
        super().__init__()
        self.seen, self.path = seen, path
        for k, v in tree.items():
            sub = isinstance(v, Mapping)
            self[k] = Tree(v, seen, (*path, k)) if sub else np.asarray(v, np.float64)

    def __getitem__(self, k):
        v = super().__getitem__(k)
        if not isinstance(v, Tree):
            self.seen.add((*self.path, k))
        return v


def ref_patchify(imgs, p):
    """MAE `patchify` (there NCHW, 'nchpwq->nhwpqc'); here NHWC: [B, N, p*p*C], (p, q, c)."""
    b, h, w, c = imgs.shape
    x = imgs.reshape(b, h // p, p, w // p, p, c)
    x = np.einsum("nhpwqc->nhwpqc", x)
    return x.reshape(b, (h // p) * (w // p), p * p * c)


def ref_sincos_1d(dim, pos):
    omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    out = np.einsum("m,d->md", pos.reshape(-1), omega)
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def ref_pos_embed(dim, gh, gw):
    """MAE `get_2d_sincos_pos_embed`: grid = meshgrid(grid_w, grid_h); the first half of the
    channels from grid[0] (the column), the second from grid[1] (the row); row-major tokens."""
    grid = np.meshgrid(np.arange(gw, dtype=np.float64), np.arange(gh, dtype=np.float64))
    return np.concatenate([ref_sincos_1d(dim // 2, grid[0]), ref_sincos_1d(dim // 2, grid[1])], 1)


def ref_linear(x, p):
    return x @ p["kernel"] + p["bias"]


def ref_layer_norm(x, p):
    p = p["ln"]
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)  # biased, as torch's LayerNorm
    return (x - mu) / np.sqrt(var + LN_EPS) * p["scale"] + p["bias"]


def ref_softmax(a):
    e = np.exp(a - a.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def ref_attention(x, p, heads):
    """timm Attention: qkv.reshape(B, N, 3, heads, hd).permute(2, 0, 3, 1, 4), q k^T * hd^-0.5."""
    b, n, d = x.shape
    hd = d // heads
    q, k, v = ref_linear(x, p["qkv"]).reshape(b, n, 3, heads, hd).transpose(2, 0, 3, 1, 4)
    attn = ref_softmax(q @ k.swapaxes(-1, -2) * hd**-0.5)
    return ref_linear((attn @ v).transpose(0, 2, 1, 3).reshape(b, n, d), p["proj"])


def ref_gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))  # nn.GELU(): the exact, erf form


def ref_block(x, p, heads, mlp_ratio):
    x = x + ref_attention(ref_layer_norm(x, p["norm1"]), p["attn"], heads)
    h = ref_gelu(ref_linear(ref_layer_norm(x, p["norm2"]), p["mlp"]["fc1"]))
    assert h.shape[-1] == int(x.shape[-1] * mlp_ratio)
    return x + ref_linear(h, p["mlp"]["fc2"])


def ref_encoder(enc, cfg, grid, images, ids_keep=None):
    """forward_encoder: embed, + pos, keep the visible tokens (in ids_keep's order), blocks, norm.
    ids_keep None: every patch (the ViT variant, downstream features)."""
    x = ref_patchify((images - cfg.pixel_mean) / cfg.pixel_std, cfg.patch_size)
    x = ref_linear(x, enc["patch_embed"]) + ref_pos_embed(cfg.enc_dim, *grid)
    if ids_keep is not None:
        x = x[np.arange(len(x))[:, None], ids_keep]
    for i in range(cfg.enc_depth):
        x = ref_block(x, enc[f"block{i}"], cfg.enc_heads, cfg.mlp_ratio)
    return ref_layer_norm(x, enc["norm"])


def ref_decoder(dec, cfg, grid, latents, ids_keep):
    """forward_decoder: embed, mask tokens at the masked places (each latent scattered back to
    its patch, ids_keep[b, j]), + pos, blocks, norm, pixel predictor."""
    x = ref_linear(latents, dec["embed"])
    b, _, d = x.shape
    full = np.broadcast_to(dec["mask_token"], (b, grid[0] * grid[1], d)).copy()
    full[np.arange(b)[:, None], ids_keep] = x
    x = full + ref_pos_embed(cfg.dec_dim, *grid)
    for i in range(cfg.dec_depth):
        x = ref_block(x, dec[f"block{i}"], cfg.dec_heads, cfg.mlp_ratio)
    return ref_linear(ref_layer_norm(x, dec["norm"]), dec["pred"])


def ref_head(head, cfg, latents):
    """The paper's head: global (mean) pool of the visible latents, FC -> ReLU -> FC (-> ReLU)."""
    h = np.maximum(ref_linear(latents.mean(1), head["fc1"]), 0.0)
    logits = ref_linear(h, head["fc2"])
    return np.maximum(logits, 0.0) if cfg.head_final_relu else logits


def ref_rec_loss(images, pred, mask, p, norm_pix):
    """forward_loss: per-patch mean squared error, summed over masked patches / their count."""
    target = ref_patchify(images, p)
    if norm_pix:
        mean = target.mean(-1, keepdims=True)
        var = target.var(-1, ddof=1, keepdims=True)
        target = (target - mean) / (var + NORM_PIX_EPS) ** 0.5
    per_patch = ((pred - target) ** 2).mean(-1)
    return (per_patch * mask).sum() / mask.sum()


def ref_cross_entropy(logits, labels):
    m = logits.max(-1)
    lse = m + np.log(np.exp(logits - m[:, None]).sum(-1))
    return np.mean(lse - logits[np.arange(len(labels)), labels])


def ref_masks(ids_restore, ratio):
    """MAE random_masking from the permutation the JAX side drew (ids_restore = argsort of
    ids_shuffle): len_keep = int(N * (1 - ratio)), ids_keep = ids_shuffle[:len_keep], mask 1 on
    the rest."""
    n = ids_restore.shape[-1]
    ids_shuffle = np.argsort(ids_restore, axis=-1)
    keep = int(n * (1 - ratio))
    mask = np.ones(ids_restore.shape)
    mask[np.arange(len(mask))[:, None], ids_shuffle[:, :keep]] = 0.0
    return ids_shuffle[:, :keep], mask


# -- the JAX side --------------------------------------------------------------------------
@functools.partial(jax.jit, static_argnums=0)
def jax_forward(model, params, images, labels, key):
    """The train step's objective (`batch_loss`) and, with the masks it draws (the same keys),
    each part's output."""
    cfg = model.cfg
    keys = step_lib.example_keys(key, jnp.int32(0), images.shape[0])
    loss, aux = step_lib.batch_loss(model, params, {"image": images, "label": labels}, keys)
    out = {"loss": loss, "rec": aux["rec"], "ce": aux["ce"]}
    ids_keep = None
    if cfg.effective_mask_ratio > 0:
        m = batch_masking(keys, model.num_patches, cfg.effective_mask_ratio)
        ids_keep = m.ids_keep
        out.update(ids_keep=m.ids_keep, ids_restore=m.ids_restore, mask=m.mask)
    out["latents"] = lat = model.encode(params["encoder"], images, ids_keep)
    if cfg.has_decoder:
        out["pred"] = pred = model.decode(params["decoder"], lat, m.ids_restore)
        target = model.patchify(images)
        for norm_pix in (False, True):
            rec = jax.vmap(losses.masked_mse, (0, 0, 0, None))(pred, target, m.mask, norm_pix)
            out[f"rec_norm_pix_{norm_pix}"] = jnp.mean(rec)
    if cfg.has_head:
        out["logits"] = model.classify(params["head"], lat)
    return out


@pytest.fixture(scope="module")
def setup(tiny_cfg):
    """Perturbed tacmae params (every leaf off its init: biases, LayerNorm scales and the mask
    token too), images near the tactile background with two almost flat patches each (their
    variance about the norm_pix eps, so the eps shows) and labels."""
    model = TacMAE.from_config(tiny_cfg.model, (32, 32, 3), 4)
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(
        lambda x: np.asarray(x + 0.1 * rng.standard_normal(x.shape), np.float32),
        jax.device_get(model.init(jax.random.key(0))),
    )
    images = np.clip(0.5 + 0.1 * rng.standard_normal((B, 32, 32, 3)), 0.0, 1.0)
    for r, c in FLAT:  # almost flat patches: variance about the norm_pix eps
        flat = 0.5 + 1e-3 * rng.standard_normal((B, 8, 8, 3))
        images[:, 8 * r : 8 * r + 8, 8 * c : 8 * c + 8] = flat
    labels = rng.integers(0, model.num_classes, B).astype(np.int32)
    return model, params, images.astype(np.float32), labels


CASES = [  # every variant, each ops setting; ops change only the modules, which tacmae has all of
    ("tacmae", "fused", {}),
    ("tacmae", "stock", {"norm_pix_loss": False, "head_final_relu": True}),
    ("mae", "fused", {"norm_pix_loss": False, "mask_ratio": 0.5}),
    ("vit", "stock", {"head_final_relu": True}),
]


def _close(name, got, want, stats, rtol=RTOL, atol=ATOL):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    diff = np.abs(got - want)
    big = np.abs(want) > 1e-3  # relative differences where the value is not about 0
    rel = diff[big] / np.abs(want[big]) if big.any() else np.zeros(1)
    stats[name] = (float(diff.max()), float(rel.max()))
    np.testing.assert_allclose(got, want, rtol=rtol, atol=atol, err_msg=name)


@pytest.mark.parametrize("variant,ops,fields", CASES, ids=[f"{v}-{o}" for v, o, _ in CASES])
def test_model_matches_numpy_reference(setup, variant, ops, fields):
    base, all_params, images, labels = setup
    cfg = dataclasses.replace(base.cfg, variant=variant, ops=ops, **fields)
    model = dataclasses.replace(base, cfg=cfg)
    parts = ["encoder"] + ["decoder"] * cfg.has_decoder + ["head"] * cfg.has_head
    params = {k: all_params[k] for k in parts}
    got = jax.device_get(jax_forward(model, params, images, labels, jax.random.key(1)))

    seen: set = set()
    ref = Tree(params, seen)
    x = images.astype(np.float64)
    grid = (32 // cfg.patch_size, 32 // cfg.patch_size)
    stats: dict = {}
    ratio = cfg.effective_mask_ratio
    if ratio > 0:  # the JAX masking against the recipe's, from the permutation it drew
        ids_keep, mask = ref_masks(got["ids_restore"], ratio)
        np.testing.assert_array_equal(got["ids_keep"], ids_keep)
        np.testing.assert_array_equal(got["mask"], mask)
        assert len({tuple(r) for r in mask}) > 1  # one mask per sample
        assert mask[:, [grid[1] * r + c for r, c in FLAT]].any()  # a flat patch is scored
    else:
        ids_keep, mask = None, None
    latents = ref_encoder(ref["encoder"], cfg, grid, x, ids_keep)
    _close("latents", got["latents"], latents, stats)
    rec = ce = 0.0
    if cfg.has_decoder:
        pred = ref_decoder(ref["decoder"], cfg, grid, latents, ids_keep)
        _close("pred", got["pred"], pred, stats)
        for norm_pix in (False, True):
            want = ref_rec_loss(x, pred, mask, cfg.patch_size, norm_pix)
            _close(f"rec norm_pix={norm_pix}", got[f"rec_norm_pix_{norm_pix}"], want, stats)
        rec = ref_rec_loss(x, pred, mask, cfg.patch_size, cfg.norm_pix_loss)
        _close("rec", got["rec"], rec, stats)
    if cfg.has_head:
        logits = ref_head(ref["head"], cfg, latents)
        _close("logits", got["logits"], logits, stats)
        ce = ref_cross_entropy(logits, labels)
        _close("ce", got["ce"], ce, stats)
    # the objective: 1.0 * rec + 0.01 * ce (tacmae), rec (mae), ce alone (vit)
    assert (cfg.lambda_rec, cfg.lambda_ce) == (1.0, 0.01)
    weights = {"tacmae": (1.0, 0.01), "mae": (1.0, 0.0), "vit": (0.0, 1.0)}[variant]
    _close("loss", got["loss"], weights[0] * rec + weights[1] * ce, stats)

    want_leaves = {(part, *path) for part in parts for path in _leaf_paths(all_params[part])}
    assert seen == want_leaves, sorted(want_leaves ^ seen)  # every parameter, no other
    print(variant, ops, {k: f"abs {a:.1e} rel {r:.1e}" for k, (a, r) in stats.items()})


def _leaf_paths(tree, path=()):
    if not isinstance(tree, Mapping):
        return [path]
    return [p for k, v in tree.items() for p in _leaf_paths(v, (*path, k))]


@pytest.mark.parametrize("ops", ["fused", "stock"])
def test_encode_features_match_numpy_reference(setup, ops):
    """`encode_features` on all patches and on a visible set `keep` (any size per image): the
    mean of the reference encoder's latents over those patches alone."""
    base, params, images, _ = setup
    model = dataclasses.replace(base, cfg=dataclasses.replace(base.cfg, ops=ops))
    rng = np.random.default_rng(1)
    keep = np.zeros((B, model.num_patches), bool)
    for i, k in enumerate((3, 7, 16)):
        keep[i, rng.choice(model.num_patches, k, replace=False)] = True
    cfg, enc = model.cfg, Tree(params["encoder"], set())
    grid = model.grid_hw
    x = images.astype(np.float64)
    stats: dict = {}
    want_all = ref_encoder(enc, cfg, grid, x).mean(1)
    got_all = tacmae_jax.encode_features(model, params["encoder"], images)
    _close("features", got_all, want_all, stats)
    got_keep = np.asarray(tacmae_jax.encode_features(model, params["encoder"], images, keep))
    for i in range(B):
        ids = np.flatnonzero(keep[i])[None]
        want = ref_encoder(enc, cfg, grid, x[i : i + 1], ids).mean(1)[0]
        _close(f"features keep[{i}]", got_keep[i], want, stats)
    print(ops, {k: f"abs {a:.1e} rel {r:.1e}" for k, (a, r) in stats.items()})


@pytest.mark.parametrize("ops", ["fused", "stock"])
def test_layer_norm_eps_matches_reference(ops):
    """The model's LayerNorm on tokens whose variance is about its eps. There an eps of 1e-5
    (torch's default) instead of the recipe's 1e-6 changes the output by more than half; in
    the whole model, whose tokens vary far more than that, it is below float32 tolerance."""
    rng = np.random.default_rng(2)
    x = (1e-3 * rng.standard_normal((4, 32))).astype(np.float32)
    p = {"scale": rng.standard_normal(32), "bias": rng.standard_normal(32)}
    p = {k: v.astype(np.float32) for k, v in p.items()}
    got = vit.LayerNorm(jnp.float32, ops).apply({"params": {"ln": p}}, x)
    want = ref_layer_norm(x.astype(np.float64), Tree({"ln": p}, set()))
    np.testing.assert_allclose(np.asarray(got), want, rtol=RTOL, atol=ATOL)
