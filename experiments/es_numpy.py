"""``poetjax.es``'s update in numpy, for running the same ES over gymnasium episodes.

The math is ``es.generation``'s (module docstring of ``poetjax.es``), formula by formula, in
float32: centred ranks of the 2K perturbation fitnesses (stable sort, NaN as -inf), the antithetic
gradient ``sum_k (r_k+ - r_k-) eps_k / (K sigma_t)``, ``add_decayed_weights(weight_decay)`` on the
negated gradient, then optax's ``adam`` (``scale_by_adam``: moments ``(1 - b) g^p + b m``, bias
correction ``m / (1 - b^t)``, ``m_hat / (sqrt(v_hat) + eps)``; ``scale_by_learning_rate`` with the
decayed rate of update ``step``). The noise is *not* drawn here: the caller passes the same eps
(K, 2720) that ``es.antithetic`` draws from the same key, so both sides perturb identically.

``NumpyES`` holds theta (2720,), Adam's mu, nu (2720,), count and the ES step (ints), all float32.
"""

from __future__ import annotations

import dataclasses

import numpy as np

B1, B2, EPS = 0.9, 0.999, 1e-8  # optax.adam defaults, as poetjax.es uses them
F32 = np.float32


@dataclasses.dataclass
class NumpyES:
    """One ES agent: mean theta (W,), Adam moments mu, nu (W,) float32, Adam count and ES step."""

    theta: np.ndarray
    mu: np.ndarray
    nu: np.ndarray
    count: int = 0
    step: int = 0

    @classmethod
    def from_weights(cls, theta) -> "NumpyES":
        theta = np.array(theta, F32).reshape(-1)
        return cls(theta=theta, mu=np.zeros_like(theta), nu=np.zeros_like(theta))

    def to_arrays(self) -> dict:
        return {"theta": self.theta, "mu": self.mu, "nu": self.nu,
                "count": np.int64(self.count), "step": np.int64(self.step)}

    @classmethod
    def from_arrays(cls, d) -> "NumpyES":
        return cls(theta=np.asarray(d["theta"], F32), mu=np.asarray(d["mu"], F32),
                   nu=np.asarray(d["nu"], F32), count=int(d["count"]), step=int(d["step"]))


def centered_ranks(x: np.ndarray) -> np.ndarray:
    """``es.centered_ranks``: (2 rank - (n - 1)) / (2 (n - 1)) in [-0.5, 0.5], stable ties."""
    x = np.asarray(x, F32)
    x = np.where(np.isnan(x), -np.inf, x).astype(F32)
    n = x.shape[0]
    if n < 2:
        return np.zeros((n,), F32)
    ranks = np.zeros((n,), F32)
    ranks[np.argsort(x, kind="stable")] = np.arange(n, dtype=F32)
    return np.clip((F32(2.0) * ranks - F32(n - 1)) / F32(2.0 * (n - 1)), -0.5, 0.5).astype(F32)


def sigma_at(cfg, step: int) -> np.float32:
    """``es.sigma_at``: max(sigma * sigma_decay^step, sigma_limit)."""
    return F32(max(F32(cfg.sigma) * np.power(F32(cfg.sigma_decay), F32(step)), F32(cfg.sigma_limit)))


def learning_rate_at(cfg, step: int) -> np.float32:
    """``es.learning_rate_at``: max(lr * lr_decay^step, lr_limit)."""
    return F32(max(F32(cfg.learning_rate) * np.power(F32(cfg.lr_decay), F32(step)),
                   F32(cfg.lr_limit)))


def perturbations(theta: np.ndarray, eps: np.ndarray, sigma) -> np.ndarray:
    """The 2K + 1 rows ``es.generation`` evaluates: [theta + sigma eps; theta - sigma eps; theta]."""
    pos = F32(sigma) * np.asarray(eps, F32)
    return np.concatenate([theta[None] + pos, theta[None] - pos, theta[None]], 0).astype(F32)


def gradient(eps: np.ndarray, fitness: np.ndarray, sigma) -> np.ndarray:
    """``es.gradient``: the ascent direction (W,) from eps (K, W) and the 2K fitnesses."""
    k = eps.shape[0]
    r = centered_ranks(fitness)
    return ((r[:k] - r[k:]) @ np.asarray(eps, F32) / (F32(k) * F32(sigma))).astype(F32)


def update(state: NumpyES, eps: np.ndarray, fitness: np.ndarray, cfg) -> NumpyES:
    """One ES update from eps (K, W) and the fitness (2K,) of the perturbations (the rows
    ``perturbations(state.theta, eps, sigma_at(cfg, state.step))``), as ``es.generation``."""
    k = eps.shape[0]
    fitness = np.asarray(fitness, F32)
    if fitness.shape != (2 * k,):
        raise ValueError(f"fitness: shape {fitness.shape} is invalid: must be (2K,) = ({2 * k},)")
    sigma = sigma_at(cfg, state.step)
    g = -gradient(eps, fitness, sigma) + F32(cfg.weight_decay) * state.theta  # add_decayed_weights
    mu = (F32(1.0 - B1) * g + F32(B1) * state.mu).astype(F32)
    nu = (F32(1.0 - B2) * (g * g) + F32(B2) * state.nu).astype(F32)
    count = state.count + 1
    mu_hat = mu / (F32(1.0) - np.power(F32(B1), F32(count)))
    nu_hat = nu / (F32(1.0) - np.power(F32(B2), F32(count)))
    direction = mu_hat / (np.sqrt(nu_hat) + F32(EPS))
    lr = F32(cfg.learning_rate) if cfg.lr_decay == 1.0 else learning_rate_at(cfg, state.count)
    theta = (state.theta + (-lr) * direction).astype(F32)
    return NumpyES(theta=theta, mu=mu, nu=nu, count=count, step=state.step + 1)
