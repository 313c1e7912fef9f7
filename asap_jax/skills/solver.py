"""Batched multistart least-squares in the unit box, shared by both skill inverses.

The paper (and the released code) runs SciPy SLSQP per segment from a couple of starts. Here
every segment × start pair is solved at once inside one jitted, vmapped XLA program:

1. **Starts.** A closed-form start (given by the caller), a grid over the first three
   parameters and uniform random starts, all in the unit box [-1, 1]^P.
2. **Adam** (optax, when ``adam_steps`` > 0) on every start in an unconstrained space
   u = tanh(z), so bounds hold by construction; otherwise the starts are only ranked by loss.
3. **Levenberg–Marquardt** on the ``num_refine`` best starts, in the unit box with projection
   onto it (a projected step can land exactly on a bound, which the tanh space only reaches
   asymptotically), then the lowest loss wins.

Measured on 1,000 segments each of generator round trips, noisy synthetic lane changes and
highway traffic tracks (T = 10, float32, 2 shared CPU cores):

* LM from the closed-form start reaches the loss floor in 4–6 iterations (exact round trips to
  ~1e-6 m). Adam alone is far slower to converge: 100 steps over all starts still leave a
  0.25 mm median round-trip error and run ~30× slower than the whole default pipeline.
* Adam before LM (30 steps on all 21 starts) changes the mean position error by < 0.1 mm on the
  lane changes and traffic tracks at ~15× the cost, so ``adam_steps`` defaults to 0: the
  starts are ranked by their loss and only the ``num_refine`` best go to LM.
* Reusing each Jacobian for two LM iterations (``lm_jacobian_every=2``) leaves the paper-
  semantics errors unchanged (lane changes: 5.19 vs 5.20 cm mean) and saves about a third of
  the time (the reference semantics keep one Jacobian per iteration, see
  :data:`asap_jax.skills.reference.REFERENCE_CONFIG`). The default reuses it for three.

On the 10,000 segments of ``python -m benchmarks.recovery``, the starts find the basin and LM
does the rest: 12 starts (the closed-form one, a 3 × 3 grid over y_e and φ_e, two random) with
10 LM iterations on the best one reach a lower mean error on every source (lane changes
5.257 cm, traffic 0.645 cm) than 21 starts (a second grid level over v_e) with 6 iterations on
the best two (5.264 / 0.648 cm), at 1.4–2× the rate. With 6 iterations four of the 300
segments SLSQP also solves stayed more than 1 mm worse than SLSQP: they had not converged.
With 10 iterations, one Jacobian per two, one segment at ``--seed 1`` had not either (3.7 mm
worse), so that seed's subset was 8.5 µm worse than SLSQP (1.8658 vs 1.8649 cm). The default,
12 iterations with one Jacobian per three (4 Jacobians instead of 5), is as fast (36.2 k
against 34.1 k segments/s on one day at seed 0) and more accurate at every seed tried: on the
subset 3.8, 11.8 and 8.0 µm better than SLSQP at seeds 0, 1, 2 (10 iterations: 7.3 better,
8.5 worse, 7.3 better), the worst segment at most 0.42 mm worse than SLSQP's, and a lower mean
over all 10,000 segments (1.7702 / 1.8098 / 1.7838 against 1.7705 / 1.8106 / 1.7842 cm). 14
iterations with one Jacobian per two fixed the same segment at 0.8× the rate.

The problem enters only through an :class:`Objective` of residuals e(u): plain least squares
(loss Σ e²) or iteratively reweighted least squares for a smoothed L1 loss.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs import validation

__all__ = [
    "Objective",
    "RecoveryConfig",
    "grid_and_random",
    "levenberg_marquardt",
    "lstsq2",
    "multistart_minimise",
    "spd_solve",
]


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """Static settings of the batched recovery (hashable; fixes the number of starts).

    Attributes:
        num_grid_lateral: grid points over y_e (reference: lat1) in the unit box.
        num_grid_heading: grid points over φ_e (reference: yaw1).
        num_grid_speed: grid points over v_e (reference: v1).
        num_random_starts: uniform random starts in [-0.9, 0.9]^k.
        analytic_start: add the closed-form least-squares start.
        adam_steps: Adam iterations on every start (0 skips the phase).
        adam_learning_rate: Adam step size in the tanh space.
        num_refine: best starts (after Adam) refined by Levenberg–Marquardt.
        lm_steps: Levenberg–Marquardt iterations.
        lm_damping: initial Marquardt damping λ (relative to diag(JᵀJ)).
        lm_jacobian_every: LM iterations per Jacobian evaluation (>= 1); ``lm_steps`` is
            rounded up to a multiple of it.
        heading_weight_m_per_rad: paper loss, weight of the heading residual (1 rad ≙ this many m).
        speed_weight_s: paper loss, weight of the speed residual (1 m/s ≙ this many m).
        l1_smoothing: ε of the Charbonnier smoothing of the reference L1 cost.
    """

    num_grid_lateral: int = 3
    num_grid_heading: int = 3
    num_grid_speed: int = 1
    num_random_starts: int = 2
    analytic_start: bool = True
    adam_steps: int = 0
    adam_learning_rate: float = 0.05
    num_refine: int = 1
    lm_steps: int = 12
    lm_damping: float = 1e-3
    lm_jacobian_every: int = 3
    heading_weight_m_per_rad: float = 1.0
    speed_weight_s: float = 0.1
    l1_smoothing: float = 1e-3

    def __post_init__(self) -> None:
        counts = {
            "num_grid_lateral": self.num_grid_lateral,
            "num_grid_heading": self.num_grid_heading,
            "num_grid_speed": self.num_grid_speed,
            "num_random_starts": self.num_random_starts,
            "adam_steps": self.adam_steps,
            "lm_steps": self.lm_steps,
        }
        owner = "RecoveryConfig"
        for name, value in counts.items():
            validation.check_int(owner, name, value, lo=0)
        validation.check_bool(owner, "analytic_start", self.analytic_start)
        validation.check_int(owner, "lm_jacobian_every", self.lm_jacobian_every, lo=1)
        validation.check_int(owner, "num_refine", self.num_refine, lo=1)
        if self.num_starts < 1:
            raise ValueError(
                "RecoveryConfig has no starts: enable analytic_start or give a grid "
                "(num_grid_* all >= 1) or num_random_starts >= 1."
            )
        if not 1 <= self.num_refine <= self.num_starts:
            raise ValueError(
                f"RecoveryConfig.num_refine must be in [1, num_starts={self.num_starts}], "
                f"got {self.num_refine}."
            )
        positive = {
            "adam_learning_rate": self.adam_learning_rate,
            "lm_damping": self.lm_damping,
            "l1_smoothing": self.l1_smoothing,
        }
        for name, value in positive.items():
            validation.check_number(owner, name, value, lo=0.0, lo_open=True)
        validation.check_number(
            owner, "heading_weight_m_per_rad", self.heading_weight_m_per_rad, lo=0.0, unit="m/rad"
        )
        validation.check_number(owner, "speed_weight_s", self.speed_weight_s, lo=0.0, unit="s")

    @property
    def num_grid(self) -> int:
        """Number of grid starts (0 if any grid axis is empty)."""
        return self.num_grid_lateral * self.num_grid_heading * self.num_grid_speed

    @property
    def num_starts(self) -> int:
        """Total starts per segment."""
        return int(self.analytic_start) + self.num_grid + self.num_random_starts


def spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """Solves a x = b for a small symmetric positive-definite matrix.

    An unrolled Cholesky in elementwise ops: under vmap over thousands of 3×3/4×4 systems this
    is far cheaper on CPU than a batched LAPACK call.

    Args:
        a: (P, P) symmetric positive-definite matrix (P static and small).
        b: (P,) right-hand side.

    Returns:
        (P,) solution x.
    """
    p = a.shape[0]
    chol = [[None] * p for _ in range(p)]
    for i in range(p):
        for j in range(i + 1):
            acc = a[i, j] - sum(chol[i][k] * chol[j][k] for k in range(j))
            if i == j:
                chol[i][j] = jnp.sqrt(jnp.maximum(acc, 1e-30))
            else:
                chol[i][j] = acc / chol[j][j]
    z = []
    for i in range(p):
        z.append((b[i] - sum(chol[i][k] * z[k] for k in range(i))) / chol[i][i])
    x = [None] * p
    for i in reversed(range(p)):
        x[i] = (z[i] - sum(chol[k][i] * x[k] for k in range(i + 1, p))) / chol[i][i]
    return jnp.stack(x)


def lstsq2(a: jax.Array, b: jax.Array, ridge: float) -> jax.Array:
    """Ridge least squares for two unknowns.

    Args:
        a: (K, 2) design matrix.
        b: (K,) targets.
        ridge: Tikhonov weight added to the diagonal of aᵀa.

    Returns:
        (2,) coefficients.
    """
    ata = a.T @ a + ridge * jnp.eye(2, dtype=a.dtype)
    return spd_solve(ata, a.T @ b)


class Objective(NamedTuple):
    """A least-squares-shaped objective over the unit box.

    ``residual(u)`` gives the raw residuals e (R,); ``weights(e)`` gives IRLS weights w (R,)
    (None for plain least squares); ``loss(e)`` is the scalar that is minimised and compared.
    With w = 1/sqrt(g² + ε²) per residual group g, Σ w·e² has the same gradient as the
    smoothed L1 loss Σ sqrt(g² + ε²), and Jᵀ w J is its Gauss–Newton curvature.
    """

    residual: Callable[[jax.Array], jax.Array]
    weights: Callable[[jax.Array], jax.Array] | None
    loss: Callable[[jax.Array], jax.Array]


def levenberg_marquardt(
    objective: Objective, u0: jax.Array, steps: int, damping: float, jacobian_every: int = 1
) -> tuple[jax.Array, jax.Array]:
    """Projected (IRLS-)Levenberg–Marquardt in the unit box for one start.

    The Jacobian is recomputed every ``jacobian_every`` iterations and reused in between (the
    chord / Shamanskii variant): a forward-mode Jacobian costs ~5 residual evaluations here.

    Args:
        objective: residuals, optional IRLS weights and loss.
        u0: (P,) start in [-1, 1]^P.
        steps: LM iterations (static), rounded up to a multiple of ``jacobian_every``.
        damping: initial Marquardt damping λ (relative to diag(JᵀJ)).
        jacobian_every: iterations per Jacobian evaluation (static, >= 1).

    Returns:
        ``(u, loss)``: (P,) best point in the unit box and () its loss.
    """
    e0 = objective.residual(u0)
    eye = 1e-9 * jnp.eye(u0.shape[0], dtype=u0.dtype)

    def step(jac_raw, carry):
        u, e, loss, lam = carry
        jac, r = jac_raw, e
        if objective.weights is not None:
            sqrt_w = jnp.sqrt(objective.weights(e))
            jac, r = jac * sqrt_w[:, None], e * sqrt_w
        # Parameters on a bound whose gradient points outward are held fixed for this step
        # (an active set); projecting a full step instead would be rejected again and again.
        grad_full = jac.T @ r
        active = ((u <= -1.0) & (grad_full > 0.0)) | ((u >= 1.0) & (grad_full < 0.0))
        jac = jnp.where(active[None, :], 0.0, jac)
        jtj = jac.T @ jac
        grad = jac.T @ r
        # Marquardt's scaling by diag(JᵀJ) makes λ unit-free; the small identity term keeps
        # the system definite when a parameter has no effect (e.g. y_e when standing still).
        system = jtj + lam * jnp.diag(jnp.diag(jtj)) + eye
        u_new = jnp.clip(u - spd_solve(system, grad), -1.0, 1.0)
        e_new = objective.residual(u_new)
        loss_new = objective.loss(e_new)
        better = loss_new < loss
        u = jnp.where(better, u_new, u)
        e = jnp.where(better, e_new, e)
        loss = jnp.where(better, loss_new, loss)
        lam = jnp.where(better, lam * 0.3, lam * 10.0)
        return u, e, loss, lam

    def outer(_, carry):
        jac_raw = jax.jacfwd(objective.residual)(carry[0])  # (R, P)
        return jax.lax.fori_loop(0, jacobian_every, lambda _, c: step(jac_raw, c), carry)

    init = (u0, e0, objective.loss(e0), jnp.asarray(damping, u0.dtype))
    num_outer = -(-steps // jacobian_every)
    u, _, loss, _ = jax.lax.fori_loop(0, num_outer, outer, init)
    return u, loss


def multistart_minimise(
    objective: Objective, starts: jax.Array, config: RecoveryConfig
) -> tuple[jax.Array, jax.Array]:
    """Minimises the objective over the unit box from many starts (phases 2 and 3).

    Args:
        objective: residuals, optional IRLS weights and loss.
        starts: (S, P) starts, clipped onto [-1, 1]^P; S >= ``config.num_refine``.
        config: Adam and LM settings (static).

    Returns:
        ``(u, loss)``: (P,) best refined point and () its loss.
    """

    def loss_fn(u: jax.Array) -> jax.Array:
        return objective.loss(objective.residual(u))

    starts = jnp.clip(starts, -1.0, 1.0)
    start_loss = jax.vmap(loss_fn)(starts)
    if config.adam_steps > 0:
        z0 = jnp.arctanh(jnp.clip(starts, -0.999, 0.999))
        optimiser = optax.adam(config.adam_learning_rate)

        def total(z: jax.Array) -> jax.Array:
            # Starts are independent, so the gradient of the sum is the per-start gradient.
            return jnp.sum(jax.vmap(loss_fn)(jnp.tanh(z)))

        def step(carry, _):
            z, opt_state = carry
            grads = jax.grad(total)(z)
            grads = jnp.where(jnp.isfinite(grads), grads, 0.0)
            updates, opt_state = optimiser.update(grads, opt_state)
            return (optax.apply_updates(z, updates), opt_state), None

        (z, _), _ = jax.lax.scan(step, (z0, optimiser.init(z0)), None, length=config.adam_steps)
        candidates = jnp.tanh(z)
        # Adam may wander off a start that was already better (the closed-form one often is).
        cand_loss = jax.vmap(loss_fn)(candidates)
        keep = cand_loss <= start_loss
        candidates = jnp.where(keep[:, None], candidates, starts)
        losses = jnp.where(keep, cand_loss, start_loss)
    else:
        candidates, losses = starts, start_loss

    losses = jnp.where(jnp.isfinite(losses), losses, jnp.inf)
    _, top = jax.lax.top_k(-losses, config.num_refine)
    refined, refined_loss = jax.vmap(
        lambda u: levenberg_marquardt(
            objective, u, config.lm_steps, config.lm_damping, config.lm_jacobian_every
        )
    )(candidates[top])
    best = jnp.argmin(refined_loss)
    return refined[best], refined_loss[best]


def grid_and_random(key: jax.Array, config: RecoveryConfig, num_params: int) -> jax.Array:
    """The grid and random starts of phase 1 in the unit box.

    Args:
        key: PRNG key for the random starts.
        config: grid sizes and number of random starts (static).
        num_params: P >= 3; the grid spans the first three parameters, the others start at 0.

    Returns:
        (num_grid + num_random_starts, P) starts.
    """
    parts = []
    if config.num_grid > 0:
        axes = [
            np.linspace(-0.8, 0.8, n) if n > 1 else np.zeros(1)
            for n in (config.num_grid_lateral, config.num_grid_heading, config.num_grid_speed)
        ]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        grid = np.concatenate([grid, np.zeros((grid.shape[0], num_params - 3))], axis=1)
        parts.append(jnp.asarray(grid, jnp.float32))
    if config.num_random_starts > 0:
        parts.append(
            jax.random.uniform(key, (config.num_random_starts, num_params), minval=-0.9, maxval=0.9)
        )
    if not parts:
        return jnp.zeros((0, num_params))
    return jnp.concatenate(parts, axis=0)
