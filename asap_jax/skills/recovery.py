"""Skill parameter recovery: θ = argmin ‖X_d − f_s(θ)‖ for demonstration segments (paper §IV-B).

The paper (and the released code) runs SciPy SLSQP per segment from a couple of starts. Here
every segment × start pair is solved at once inside one jitted, vmapped XLA program:

1. **Starts.** A closed-form start (linear least squares: the speed cubic is linear in (v_e, a_e)
   given (v0, a0), and the path cubic is linear in its two free coefficients given the demo's
   x coordinates), a grid over (y_e, φ_e, v_e) and uniform random starts, all in the unit box.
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
  starts are ranked by their loss and only the ``num_refine`` best go to LM. Two refined starts
  instead of one lower the lane-change mean error by ~0.5 mm.
* Reusing each Jacobian for two LM iterations (``lm_jacobian_every=2``) leaves the paper-
  semantics errors unchanged (lane changes: 5.19 vs 5.20 cm mean) and saves about a third of
  the time. On the reference semantics it raised the mean round-trip L1 cost from 0.002 to
  0.006, so :data:`REFERENCE_CONFIG` keeps one Jacobian per iteration and 8 iterations.
* Reference semantics: plain LM on the Charbonnier residuals stalls (mean L1 cost 1.6 on exact
  round trips); IRLS weights make LM converge (mean L1 cost 0.002, median 3e-5).

Both semantics share this machinery through an objective of residuals e(u). The paper loss is
Σ e². For the reference semantics the original's non-smooth L1 cost is smoothed to
Σ sqrt(g² + ε²) over its terms g (per-point position norm, |Δv|, |Δyaw_deg|) and minimised by
iteratively reweighted LM (weights 1/sqrt(g² + ε²)); the true L1 cost is what is reported.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

from asap_jax.skills import paper, reference
from envs import validation

__all__ = [
    "REFERENCE_CONFIG",
    "RecoveryConfig",
    "RecoveryResult",
    "make_recovery",
    "make_reference_recovery",
    "recover",
    "recover_one",
    "recover_reference",
    "reference_cost",
    "segment_demonstration",
]

# Bounds of the original's SLSQP (shrunk by 0.1 so arctanh of the normalised action is finite).
REFERENCE_LOW = np.array([-4.9, -29.9, 0.1])  # lat_m, yaw_deg, v1 (m/s)
REFERENCE_HIGH = np.array([4.9, 29.9, 9.9])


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
    num_grid_speed: int = 2
    num_random_starts: int = 2
    analytic_start: bool = True
    adam_steps: int = 0
    adam_learning_rate: float = 0.05
    num_refine: int = 2
    lm_steps: int = 6
    lm_damping: float = 1e-3
    lm_jacobian_every: int = 2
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


# Defaults of the reference-semantics recovery: its lat/yaw are only weakly identifiable from
# the executed third of the 30-m path, so it gets a fresh Jacobian every LM iteration.
REFERENCE_CONFIG = RecoveryConfig(lm_steps=8, lm_jacobian_every=1)


class RecoveryResult(NamedTuple):
    """Recovered skills for a batch of segments (leading dims as the input's).

    Attributes:
        theta: (..., 4) physical parameters (y_e [m], φ_e [rad], v_e [m/s], a_e [m/s²]).
        action: (..., 4) the same in the unit box [-1, 1]^4.
        error: (...,) mean position error over the T states, in m.
        loss: (...,) final value of the least-squares loss (see :func:`recover_one`).
        trajectory: (..., T, 5) the regenerated skill.
    """

    theta: jax.Array
    action: jax.Array
    error: jax.Array
    loss: jax.Array
    trajectory: jax.Array


# --------------------------------------------------------------------------------------------
# Generic optimiser: Adam over many starts, then projected Levenberg–Marquardt.


def _spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """Solves a x = b for a small symmetric positive-definite (P, P) matrix.

    An unrolled Cholesky in elementwise ops: under vmap over thousands of 3×3/4×4 systems this
    is far cheaper on CPU than a batched LAPACK call.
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


class _Objective(NamedTuple):
    """A least-squares-shaped objective over the unit box.

    ``residual(u)`` gives the raw residuals e (R,); ``weights(e)`` gives IRLS weights w (R,)
    (None for plain least squares); ``loss(e)`` is the scalar that is minimised and compared.
    With w = 1/sqrt(g² + ε²) per residual group g, Σ w·e² has the same gradient as the
    smoothed L1 loss Σ sqrt(g² + ε²), and Jᵀ w J is its Gauss–Newton curvature.
    """

    residual: Callable[[jax.Array], jax.Array]
    weights: Callable[[jax.Array], jax.Array] | None
    loss: Callable[[jax.Array], jax.Array]


def _levenberg_marquardt(
    objective: _Objective, u0: jax.Array, steps: int, damping: float, jacobian_every: int = 1
) -> tuple[jax.Array, jax.Array]:
    """Projected (IRLS-)Levenberg–Marquardt in the unit box for one start: returns (u, loss).

    The Jacobian is recomputed every ``jacobian_every`` iterations and reused in between (the
    chord / Shamanskii variant): a forward-mode Jacobian costs ~5 residual evaluations here.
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
        u_new = jnp.clip(u - _spd_solve(system, grad), -1.0, 1.0)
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


def _multistart_minimise(
    objective: _Objective, starts: jax.Array, config: RecoveryConfig
) -> tuple[jax.Array, jax.Array]:
    """Minimises the objective over the unit box from (S, P) starts; returns the best (u, loss)."""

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
        lambda u: _levenberg_marquardt(
            objective, u, config.lm_steps, config.lm_damping, config.lm_jacobian_every
        )
    )(candidates[top])
    best = jnp.argmin(refined_loss)
    return refined[best], refined_loss[best]


def _grid_and_random(key: jax.Array, config: RecoveryConfig, num_params: int) -> jax.Array:
    """(num_grid + num_random_starts, num_params) unit-box starts; extra params start at 0."""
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


def _lstsq2(a: jax.Array, b: jax.Array, ridge: float) -> jax.Array:
    """Ridge least squares for two unknowns: a (K, 2), b (K,) -> (2,)."""
    ata = a.T @ a + ridge * jnp.eye(2, dtype=a.dtype)
    return _spd_solve(ata, a.T @ b)


def _chord_distance(xy: jax.Array) -> jax.Array:
    """(K, 2) positions after the origin -> (K,) cumulative polyline distance from the origin."""
    pts = jnp.concatenate([jnp.zeros((1, 2), xy.dtype), xy], axis=0)
    sq = jnp.sum(jnp.diff(pts, axis=0) ** 2, axis=-1)
    step = jnp.where(sq > 0.0, jnp.sqrt(jnp.where(sq > 0.0, sq, 1.0)), 0.0)
    return jnp.sum(
        step[:, None] * jnp.asarray(np.triu(np.ones((step.shape[0],) * 2)), step.dtype), axis=0
    )


# --------------------------------------------------------------------------------------------
# Paper semantics.


def _paper_analytic_start(
    space: paper.SkillSpace, segment: jax.Array, v0: jax.Array, a0: jax.Array
) -> jax.Array:
    """Closed-form (4,) unit start from the least-squares fits of both cubics."""
    dtype = segment.dtype
    duration = space.duration_s
    t = jnp.arange(1, space.horizon + 1, dtype=dtype) * space.dt
    v0c = jnp.clip(v0, 0.0, space.max_speed_mps)
    # v(t) − v0 − a0 t = b2 t² + b3 t³ (speed column) or its integral (distance from positions).
    if segment.shape[-1] >= 4:
        basis = jnp.stack([t**2, t**3], axis=-1)
        target = segment[:, 3] - v0c - a0 * t
    else:
        basis = jnp.stack([t**3 / 3.0, t**4 / 4.0], axis=-1)
        target = _chord_distance(segment[:, :2]) - v0c * t - 0.5 * a0 * t**2
    b2, b3 = _lstsq2(basis, target, 1e-9)
    v_e = v0c + a0 * duration + b2 * duration**2 + b3 * duration**3
    a_e = a0 + 2.0 * b2 * duration + 3.0 * b3 * duration**2

    # With ξ = x/x_e the path is y = y_e·(3ξ² − 2ξ³) + x_e·tan φ_e·(ξ³ − ξ²): linear in
    # (y_e, x_e·tan φ_e) at the demo's x coordinates, the endpoint at the travelled distance.
    x_e = jnp.maximum(_chord_distance(segment[:, :2])[-1], space.min_path_length_m)
    xi = segment[:, 0] / x_e
    basis = jnp.stack([3.0 * xi**2 - 2.0 * xi**3, xi**3 - xi**2], axis=-1)
    y_e, slope_x_e = _lstsq2(basis, segment[:, 1], 1e-6)
    phi_e = jnp.arctan(slope_x_e / x_e)
    theta = jnp.stack([y_e, phi_e, v_e, a_e])
    theta = jnp.where(jnp.isfinite(theta), theta, 0.0)
    return paper.to_unit(space, theta)


def _paper_residual_fn(
    space: paper.SkillSpace,
    config: RecoveryConfig,
    segment: jax.Array,
    v0: jax.Array,
    a0: jax.Array,
) -> Callable[[jax.Array], jax.Array]:
    low = jnp.asarray(space.low, segment.dtype)
    high = jnp.asarray(space.high, segment.dtype)
    num_cols = segment.shape[-1]

    def residual(u: jax.Array) -> jax.Array:
        theta = low + 0.5 * (u + 1.0) * (high - low)
        traj = paper.generate(space, theta, v0, a0)
        parts = [traj[:, :2] - segment[:, :2]]
        if num_cols >= 3 and config.heading_weight_m_per_rad > 0:
            dh = traj[:, 2] - segment[:, 2]
            dh = jnp.arctan2(jnp.sin(dh), jnp.cos(dh))
            parts.append(config.heading_weight_m_per_rad * dh[:, None])
        if num_cols >= 4 and config.speed_weight_s > 0:
            parts.append(config.speed_weight_s * (traj[:, 3] - segment[:, 3])[:, None])
        # Dividing by sqrt(T) makes the loss a per-step mean, comparable across horizons.
        return jnp.concatenate(parts, axis=-1).reshape(-1) / math.sqrt(space.horizon)

    return residual


def recover_one(
    space: paper.SkillSpace,
    config: RecoveryConfig,
    segment: jax.Array,
    v0: jax.Array,
    a0: jax.Array,
    key: jax.Array,
) -> RecoveryResult:
    """Recovers the skill of ONE segment (paper semantics); vmap for batches.

    The loss is the per-step mean of the squared position error (m²) plus, when the segment
    has those columns, (w_h·Δheading)² with w_h = ``heading_weight_m_per_rad`` (Δheading
    wrapped to (-π, π]) and (w_v·Δspeed)² with w_v = ``speed_weight_s``.

    Args:
        space: the skill space (static).
        config: recovery settings (static).
        segment: (T, C) ego-frame states after the start, C ≥ 2: [x, y(, heading, speed, ...)].
        v0: () start speed in m/s.
        a0: () start acceleration in m/s².
        key: PRNG key for the random starts.

    Returns:
        A :class:`RecoveryResult` with unbatched fields.
    """
    segment = jnp.asarray(segment)
    if segment.ndim != 2 or segment.shape[0] != space.horizon or segment.shape[1] < 2:
        raise ValueError(
            f"segment must have shape (horizon={space.horizon}, C>=2), got {segment.shape}."
        )
    dtype = jnp.result_type(segment, float)
    segment = segment.astype(dtype)
    v0 = jnp.asarray(v0, dtype)
    a0 = jnp.asarray(a0, dtype)
    starts = _grid_and_random(key, config, 4).astype(dtype)
    if config.analytic_start:
        starts = jnp.concatenate([_paper_analytic_start(space, segment, v0, a0)[None], starts])
    residual_fn = _paper_residual_fn(space, config, segment, v0, a0)
    objective = _Objective(residual=residual_fn, weights=None, loss=lambda e: jnp.sum(e**2))
    u, loss = _multistart_minimise(objective, starts, config)
    theta = paper.to_physical(space, u)
    traj = paper.generate(space, theta, v0, a0)
    error = jnp.mean(jnp.linalg.norm(traj[:, :2] - segment[:, :2], axis=-1))
    return RecoveryResult(theta=theta, action=u, error=error, loss=loss, trajectory=traj)


@functools.lru_cache(maxsize=32)
def make_recovery(
    space: paper.SkillSpace, config: RecoveryConfig = RecoveryConfig()
) -> Callable[[ArrayLike, ArrayLike, ArrayLike, jax.Array], RecoveryResult]:
    """Returns ``recover_batch(segments, v0, a0, key) -> RecoveryResult``, jitted once.

    ``segments`` is (B, T, C), ``v0`` and ``a0`` are (B,); one key is split over the batch.
    Calls with the same shapes and dtypes reuse the compiled program, and the factory is
    memoised per (space, config), so every caller shares one compiled program.
    """

    def recover_batch(segments, v0, a0, key):
        segments = jnp.asarray(segments)
        keys = jax.random.split(key, segments.shape[0])
        return jax.vmap(functools.partial(recover_one, space, config))(segments, v0, a0, keys)

    return jax.jit(recover_batch)


def recover(
    space: paper.SkillSpace,
    segments: ArrayLike,
    v0: ArrayLike,
    a0: ArrayLike,
    *,
    key: jax.Array,
    config: RecoveryConfig = RecoveryConfig(),
) -> RecoveryResult:
    """Recovers paper-semantics skills for a batch of segments (one jitted XLA program).

    Args:
        space: the skill space.
        segments: (B, T, C) ego-frame states, C ≥ 2 ([x, y(, heading, speed)]).
        v0: (B,) start speeds in m/s.
        a0: (B,) start accelerations in m/s².
        key: PRNG key for the random starts.
        config: recovery settings.

    Returns:
        :class:`RecoveryResult` with theta (B, 4), action (B, 4), error (B,) in m, loss (B,),
        trajectory (B, T, 5).
    """
    segments = jnp.asarray(segments)
    if segments.ndim != 3:
        raise ValueError(f"segments must have shape (B, T, C), got {segments.shape}.")
    batch = segments.shape[0]
    v0 = jnp.broadcast_to(jnp.asarray(v0, segments.dtype), (batch,))
    a0 = jnp.broadcast_to(jnp.asarray(a0, segments.dtype), (batch,))
    return make_recovery(space, config)(segments, v0, a0, key)


def segment_demonstration(
    world_states: ArrayLike, horizon: int, dt: float = 0.1
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Cuts a demonstration into consecutive non-overlapping T-step segments.

    State i is the start of window j = i // T only for i = j·T; the window holds the next T
    states, expressed in the ego frame of that start state (paper: "sequentially splitting the
    demonstration trajectory into segments, each with a length of T").

    Args:
        world_states: (N, C ≥ 4) states at 0.1-s spacing, columns [x, y, heading, speed].
        horizon: T, steps per segment (static).
        dt: state spacing in s (for the start acceleration).

    Returns:
        segments (M, T, 4) ego-frame [x, y, heading, speed] with M = (N − 1) // T;
        v0 (M,) start speeds in m/s; a0 (M,) start accelerations in m/s² (backward difference
        of the speed, 0 for the first state); origins (M, 3) world [x, y, heading] of each start.
    """
    world_states = jnp.asarray(world_states)
    if world_states.ndim != 2 or world_states.shape[1] < 4:
        raise ValueError(f"world_states must have shape (N, C>=4), got {world_states.shape}.")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 step, got {horizon}.")
    num = (world_states.shape[0] - 1) // horizon
    if num < 1:
        raise ValueError(
            f"need at least horizon + 1 = {horizon + 1} states for one segment, "
            f"got {world_states.shape[0]}."
        )
    return _segment(world_states[:, :4], horizon, num, dt)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _segment(states: jax.Array, horizon: int, num: int, dt: float):
    starts = jnp.arange(num) * horizon
    windows = states[starts[:, None] + 1 + jnp.arange(horizon)[None, :]]  # (M, T, 4)
    origins = states[starts][:, :3]
    segments = jax.vmap(paper.to_ego)(windows, origins[:, :2], origins[:, 2])
    v0 = states[starts, 3]
    prev = jnp.maximum(starts - 1, 0)
    a0 = jnp.where(starts > 0, (states[starts, 3] - states[prev, 3]) / dt, 0.0)
    return segments, v0, a0, origins


# --------------------------------------------------------------------------------------------
# Reference semantics.


def reference_cost(generated: ArrayLike, window: ArrayLike) -> jax.Array:
    """The original's L1 cost for one window: Σ‖Δp‖₂ + Σ|Δv| + Σ|Δyaw_deg| over all points.

    Args:
        generated: (K, 4) [x, y, speed, yaw_deg] from :func:`reference.generate`.
        window: (K, 4) the demonstrated window in the same format.

    Returns:
        () cost (m + m/s + deg, summed as in the original).
    """
    generated, window = jnp.asarray(generated), jnp.asarray(window)
    diff = generated - window
    return (
        jnp.sum(jnp.linalg.norm(diff[:, :2], axis=-1))
        + jnp.sum(jnp.abs(diff[:, 2]))
        + jnp.sum(jnp.abs(diff[:, 3]))
    )


def _reference_v0(window: jax.Array) -> jax.Array:
    # The original mixes speed (m/s) and yaw (deg) of point 0 here; reproduced on purpose.
    return jnp.clip(jnp.sqrt(window[0, 2] ** 2 + window[0, 3] ** 2), 0.1, 9.9)


def _reference_analytic_start(window: jax.Array, v0: jax.Array) -> jax.Array:
    dtype = window.dtype
    horizon = window.shape[0] - 1
    t = jnp.arange(1, horizon + 1, dtype=dtype) * reference.STEP_S
    T = reference.SPEED_HORIZON_S
    # With b3 = 2(v0 − v1)/T³ and b2 = −1.5·b3·T: S(t) − v0·t = (v0 − v1)·g(t), linear in v1.
    g = (2.0 / T**3) * (t**4 / 4.0 - 0.5 * T * t**3)
    dist = _chord_distance(window[1:, :2])
    dv = jnp.sum((dist - v0 * t) * g) / jnp.maximum(jnp.sum(g * g), 1e-12)
    v1 = v0 - dv
    x, y = window[1:, 0], window[1:, 1]
    H = reference.PATH_LENGTH_M
    # Fit in x/H so the 2×2 normal equations stay well conditioned.
    c = _lstsq2(jnp.stack([(x / H) ** 2, (x / H) ** 3], axis=-1), y, 1e-6)
    lat = c[0] + c[1]
    yaw = jnp.rad2deg(jnp.arctan((2.0 * c[0] + 3.0 * c[1]) / H))
    params = jnp.stack([lat, yaw, v1])
    params = jnp.where(jnp.isfinite(params), params, 0.0)
    return _reference_to_unit(params)


def _reference_to_unit(params: jax.Array) -> jax.Array:
    low = jnp.asarray(REFERENCE_LOW, params.dtype)
    high = jnp.asarray(REFERENCE_HIGH, params.dtype)
    return jnp.clip(2.0 * (params - low) / (high - low) - 1.0, -1.0, 1.0)


def _reference_from_unit(u: jax.Array) -> jax.Array:
    low = jnp.asarray(REFERENCE_LOW, u.dtype)
    high = jnp.asarray(REFERENCE_HIGH, u.dtype)
    return low + 0.5 * (u + 1.0) * (high - low)


def _reference_recover_one(
    config: RecoveryConfig, window: jax.Array, v0: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    horizon = window.shape[0] - 1
    eps2 = config.l1_smoothing**2

    def residual(u: jax.Array) -> jax.Array:
        p = _reference_from_unit(u)
        gen = reference.generate(p[0], p[1], v0, p[2], horizon)
        return (gen - window).reshape(-1)  # (K·4,) [dx, dy, dv, dyaw_deg] per point

    def group_sq(e: jax.Array) -> jax.Array:
        # The position error enters as one Euclidean norm per point, speed and yaw as |·|.
        d = e.reshape(-1, 4) ** 2
        pos = d[:, 0] + d[:, 1]
        return jnp.stack([pos, pos, d[:, 2], d[:, 3]], axis=-1).reshape(-1)

    def weights(e: jax.Array) -> jax.Array:
        return 1.0 / jnp.sqrt(group_sq(e) + eps2)

    def smoothed_l1(e: jax.Array) -> jax.Array:
        d = e.reshape(-1, 4) ** 2
        return jnp.sum(jnp.sqrt(d[:, 0] + d[:, 1] + eps2) + jnp.sqrt(d[:, 2:] + eps2).sum(-1))

    objective = _Objective(residual=residual, weights=weights, loss=smoothed_l1)
    starts = _grid_and_random(key, config, 3).astype(window.dtype)
    # The original's two SLSQP starts (0 m, ±15°, 5 m/s) are always among the candidates.
    original = _reference_to_unit(jnp.asarray([[0.0, 15.0, 5.0], [0.0, -15.0, 5.0]], window.dtype))
    starts = jnp.concatenate([original, starts])
    if config.analytic_start:
        starts = jnp.concatenate([_reference_analytic_start(window, v0)[None], starts])
    cfg = dataclasses.replace(config, num_refine=min(config.num_refine, starts.shape[0]))
    u, _ = _multistart_minimise(objective, starts, cfg)
    params = _reference_from_unit(u)
    cost = reference_cost(reference.generate(params[0], params[1], v0, params[2], horizon), window)
    # As in the original, dynamic_constraint is applied to the returned solution.
    bound = reference.MAX_ACCEL_MPS2 * horizon
    params = params.at[2].set(jnp.clip(params[2], v0 - bound, v0 + bound))
    return params, cost


def make_reference_recovery(
    config: RecoveryConfig | None = None,
) -> Callable[[ArrayLike, ArrayLike | None, jax.Array], tuple[jax.Array, jax.Array]]:
    """Returns ``recover_batch(windows, v0, key) -> (params, cost)``, jitted once per shape.

    ``windows`` is (N, horizon + 1, 4); ``v0=None`` re-derives the start speeds from the windows
    as the original does, in a separate small program, so both forms share one compiled solver.
    ``config=None`` means :data:`REFERENCE_CONFIG`. Memoised per config.
    """
    return _make_reference_recovery(REFERENCE_CONFIG if config is None else config)


@functools.lru_cache(maxsize=32)
def _make_reference_recovery(config: RecoveryConfig):

    @jax.jit
    def solve(windows, v0, key):
        keys = jax.random.split(key, windows.shape[0])
        return jax.vmap(functools.partial(_reference_recover_one, config))(windows, v0, keys)

    def recover_batch(windows, v0, key):
        windows = jnp.asarray(windows)
        if windows.ndim != 3 or windows.shape[-1] != 4 or windows.shape[1] < 2:
            raise ValueError(f"windows must have shape (N, horizon + 1, 4), got {windows.shape}.")
        windows = windows.astype(jnp.result_type(windows, float))
        if v0 is None:
            v0 = _derive_reference_v0(windows)
        v0 = jnp.broadcast_to(jnp.asarray(v0, windows.dtype), windows.shape[:1])
        return solve(windows, v0, key)

    recover_batch.solve = solve
    return recover_batch


@jax.jit
def _derive_reference_v0(windows: jax.Array) -> jax.Array:
    return jax.vmap(_reference_v0)(windows)


def recover_reference(
    windows: ArrayLike,
    v0: ArrayLike | None = None,
    *,
    key: jax.Array | None = None,
    config: RecoveryConfig | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Recovers reference-semantics parameters (the original's SLSQP problem, batched).

    Minimises the original L1 cost (:func:`reference_cost`) within the original bounds
    lat ∈ [−4.9, 4.9] m, yaw ∈ [−29.9, 29.9]°, v1 ∈ [0.1, 9.9] m/s, from the original's two
    starts plus the starts of ``config``.

    Args:
        windows: (N, K, 4) windows [x, y, speed, yaw_deg], K = horizon + 1 (start included).
        v0: (N,) start speeds in m/s, or None to re-derive them as the original does,
            clip(sqrt(w[0, 2]² + w[0, 3]²), 0.1, 9.9).
        key: PRNG key for the random starts (default: key 0).
        config: recovery settings (None: :data:`REFERENCE_CONFIG`).

    Returns:
        params (N, 3) [lat_m, yaw_deg, v1 (m/s)], with v1 clipped by ``dynamic_constraint`` as
        the original does; cost (N,) the true (unsmoothed) L1 cost.
    """
    if key is None:
        key = jax.random.key(0)
    return make_reference_recovery(config)(windows, v0, key)
