"""A linear probe on frozen features: each feature standardised with the training set's mean
and variance (computed once, no affine), then a linear classifier (init std 0.01) trained with
SGD and selected on a validation split.

It is not the reference MAE's probe (facebookresearch/mae `main_linprobe.py`), which puts a
non-affine BatchNorm before the linear layer (batch statistics while training, running ones
after) and trains it with LARS: here the normalisation is fixed data-set statistics and the
optimizer is SGD with momentum 0.9, a cosine schedule and optional weight decay, as a cheap,
deterministic probe for small data sets.

The whole fit is one jitted program: epochs of SGD over shuffled minibatches (`lax.scan`),
validation accuracy after every epoch, and the weights of the best validation epoch kept (ties
go to the earliest).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

NORM_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class LinearProbe:
    mean: np.ndarray  # [F] feature mean of the training set
    var: np.ndarray  # [F] feature variance of the training set
    w: np.ndarray  # [F, K]
    b: np.ndarray  # [K]
    best_epoch: int
    val_accuracy: float

    def logits(self, feats: np.ndarray) -> np.ndarray:
        z = (feats - self.mean) / np.sqrt(self.var + NORM_EPS)
        return z @ self.w + self.b

    def predict(self, feats: np.ndarray) -> np.ndarray:
        return np.argmax(self.logits(feats), axis=-1)


def accuracy(pred: np.ndarray, labels: np.ndarray) -> float:
    return float(np.mean(np.asarray(pred) == np.asarray(labels))) if len(labels) else float("nan")


def confusion_matrix(pred: np.ndarray, labels: np.ndarray, num_classes: int) -> np.ndarray:
    """[true, predicted] counts."""
    cm = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(cm, (np.asarray(labels), np.asarray(pred)), 1)
    return cm


def fit_linear_probe(
    train_x: np.ndarray,
    train_y: np.ndarray,
    val_x: np.ndarray,
    val_y: np.ndarray,
    num_classes: int,
    *,
    epochs: int = 100,
    lr: float = 0.1,
    weight_decay: float = 0.0,
    batch_size: int = 256,
    seed: int = 0,
) -> LinearProbe:
    """Fit on (train_x [N, F], train_y [N]); select the epoch by accuracy on the val split."""
    train_x = np.asarray(train_x, np.float32)
    mean, var = train_x.mean(0), train_x.var(0)
    z = (train_x - mean) / np.sqrt(var + NORM_EPS)
    zv = (np.asarray(val_x, np.float32) - mean) / np.sqrt(var + NORM_EPS)
    bs = int(min(batch_size, len(z)))
    w, b, best_epoch, best_acc = _fit(
        jnp.asarray(z),
        jnp.asarray(train_y, jnp.int32),
        jnp.asarray(zv),
        jnp.asarray(val_y, jnp.int32),
        jax.random.key(seed),
        num_classes,
        epochs,
        bs,
        float(lr),
        float(weight_decay),
    )
    return LinearProbe(mean, var, np.asarray(w), np.asarray(b), int(best_epoch), float(best_acc))


@functools.partial(jax.jit, static_argnums=(5, 6, 7, 8, 9))
def _fit(z, y, zv, yv, key, num_classes, epochs, batch_size, lr, weight_decay):
    n, f = z.shape
    steps_per_epoch = n // batch_size
    tx = optax.chain(
        optax.add_decayed_weights(weight_decay),
        optax.sgd(optax.cosine_decay_schedule(lr, epochs * steps_per_epoch), momentum=0.9),
    )
    k_init, k_data = jax.random.split(key)
    params = {
        "w": 0.01 * jax.random.normal(k_init, (f, num_classes)),
        "b": jnp.zeros((num_classes,)),
    }

    def loss_fn(p, xb, yb):
        logits = xb @ p["w"] + p["b"]
        return jnp.mean(optax.softmax_cross_entropy_with_integer_labels(logits, yb))

    def sgd_step(carry, idx):
        p, opt = carry
        grads = jax.grad(loss_fn)(p, z[idx], y[idx])
        updates, opt = tx.update(grads, opt, p)
        return (optax.apply_updates(p, updates), opt), None

    def val_acc(p):
        if zv.shape[0] == 0:
            return jnp.float32(0.0)
        return jnp.mean(jnp.argmax(zv @ p["w"] + p["b"], -1) == yv)

    def epoch(carry, k):
        p, opt, best_p, best_e, best_a, e = carry
        order = jax.random.permutation(k, n)[: steps_per_epoch * batch_size]
        (p, opt), _ = jax.lax.scan(sgd_step, (p, opt), order.reshape(steps_per_epoch, -1))
        acc = val_acc(p)
        better = acc > best_a
        best_p = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), p, best_p)
        return (p, opt, best_p, jnp.where(better, e, best_e), jnp.maximum(acc, best_a), e + 1), None

    init = (params, tx.init(params), params, jnp.int32(0), jnp.float32(-1.0), jnp.int32(1))
    (_, _, best, best_e, best_a, _), _ = jax.lax.scan(epoch, init, jax.random.split(k_data, epochs))
    return best["w"], best["b"], best_e, best_a
