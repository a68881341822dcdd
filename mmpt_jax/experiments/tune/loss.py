"""The differentiable part of ``mmpt tune``: parameterisation, loss, gradient.

Legend. ``theta`` (``raw``) is the unconstrained vector the optimiser moves;
:class:`Space` maps it to planner parameters so that every constraint of
docs/model.md holds by construction: a weight, gain or range ``p = exp(theta)``
(positive); ``kappa = sigmoid(theta)`` (in (0, 1), docs/model.md, "Repulsive fields"); the
deformation gains ``k_s = exp(a)``, ``k_e = k_s · sigmoid(b)`` (``k_s > k_e > 0``, docs/model.md,
"DVB deformation"; with only one of them tuned, ``k_s = k_e + exp(a)`` or ``k_e = k_s ·
sigmoid(b)`` against the fixed other). The loss of one environment is the
mean over T closed-loop steps (:func:`mmpt_jax.sim.rollout.closed_loop_step`) of
a weighted sum of ground-truth metrics (:mod:`mmpt_jax.sim.metrics`):

    ℓ = w_track ‖x_B − x_Bd‖ + w_effort (‖u_B(0)‖² + max_k ‖u_k(0) + f_k‖²)
      + w_clear Σ_c s · softplus((margin − c) / s) + w_roll phi²
      + w_joint mean_k max_j |θ̇_kj|
      + w_lost s · softplus((‖x_B − x_T‖ − (d_des + LOST_MARGIN − slack)) / s)

with ``c`` every minimum clearance (the seven of docs/model.md, "The closed loop" and the target's;
``+inf`` where nothing real is near is replaced by a large finite value
before the softplus, so its gradient is exactly 0; a NaN clearance is kept,
so the loss is NaN and ``mmpt tune`` stops: docs/tuning.md, "Non-finite
loss"). The last term penalises
falling behind the target: ``metrics.target_lost`` counts a step as lost
beyond ``d_des + LOST_MARGIN`` (1 m), a step function with no gradient; the
softplus hinge starts ``slack`` (``lost_slack``) before that line, so the loss
sees a stall coming, and grows linearly beyond it (gradient ``w_lost`` per
metre, through ``‖x_B − x_T‖``, a :func:`mmpt_jax.common.safe.norm`, and through
``d_des``, which moves with ``delta``). Each step ``i`` of an environment
draws its world noise from ``fold_in(key, i)``, as :class:`rollout.Runner`
does, so a training or validation loss is that of the run ``Runner`` makes.
Gradients go through the
whole loop: the ADMM iterations unrolled (the planner's QPs use
``qp.Settings(implicit_diff=False)``), the roll's projected gradient and
polish, the fields, the deformation and the world. Each step of the scan is
rematerialised (``jax.checkpoint``): the backward pass keeps only the carry of
every step and recomputes one step's internals at a time, so memory grows
with T · (carry) instead of T · (everything a step computes).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from mmpt_jax.common import devices
from mmpt_jax.common.pytree import pytree
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.system import make_system
from mmpt_jax.sim import metrics, rollout

Array = Any

POSITIVE = "dvb_w_u dvb_w_x form_w_u form_w_x roll_w1 roll_w2 delta F_max k_ang delta_ang".split()
UNIT = ("kappa",)
GAINS = ("k_s", "k_e")
TUNABLE = (*POSITIVE, *UNIT, *GAINS)
FAR = 1e3  # m: stands in for a clearance of +inf (nothing real near)


def _logit(p: float) -> float:
    return math.log(p) - math.log1p(-p)


@dataclass(frozen=True)
class Space:
    """Which parameters are tuned (static: it sets the program), in TOML order."""

    names: tuple[str, ...]

    def initial(self, p: Params) -> Array:
        """theta for the values in ``p`` (Python floats, all strictly inside
        their domain: checked by the config)."""
        out = []
        for n in self.names:
            v = float(getattr(p, n))
            if n in POSITIVE:
                out.append(math.log(v))
            elif n == "kappa":
                out.append(_logit(v))
            elif n == "k_s":
                out.append(math.log(v if "k_e" in self.names else v - float(p.k_e)))
            else:  # k_e
                out.append(_logit(v / float(p.k_s)))
        return jnp.asarray(out, jnp.float32)

    def values(self, theta: Array, p: Params) -> dict[str, Array]:
        """The tuned parameters for ``theta`` (constraints hold by construction;
        a value is capped at the top of its valid range, ``Params.valid_range``)."""
        t = dict(zip(self.names, theta, strict=True))
        top = lambda n: Params.valid_range(n)[1]
        out = {n: jnp.minimum(jnp.exp(t[n]), top(n)) for n in self.names if n in POSITIVE}
        if "kappa" in t:
            out["kappa"] = jax.nn.sigmoid(t["kappa"])
        if "k_s" in t:
            k_s = jnp.exp(t["k_s"]) + (0.0 if "k_e" in t else p.k_e)
            out["k_s"] = jnp.minimum(k_s, top("k_s"))
        if "k_e" in t:
            out["k_e"] = out.get("k_s", p.k_s) * jax.nn.sigmoid(t["k_e"])
        return out

    def apply(self, theta: Array, p: Params) -> Params:
        return p.with_overrides(**self.values(theta, p))


@pytree
class LossWeights:
    """Weights of the loss terms and the clearance penalty's shape (traced)."""

    tracking: Array = 1.0
    effort: Array = 0.05
    clearance: Array = 10.0
    roll: Array = 0.1
    joint_speed: Array = 0.01
    margin: Array = 0.3  # m: clearances below this are penalised
    softness: Array = 0.05  # m: width of the softplus knee
    target_lost: Array = 5.0  # weight of the falling-behind-the-target hinge
    lost_slack: Array = 0.5  # m: the hinge starts this far before "target lost"


TERMS = ("tracking", "effort", "clearance", "roll", "joint_speed", "target_lost")


def lost_term(target_distance: Array, d_des: Array, w: LossWeights) -> Array:
    """``s · softplus((dist − (d_des + LOST_MARGIN − slack)) / s)``: ≈ 0 while the
    DVB keeps within ``d_des + LOST_MARGIN − slack`` of the target, then ≈ the
    excess (m)."""
    edge = d_des + metrics.LOST_MARGIN - w.lost_slack
    return w.softness * jax.nn.softplus((target_distance - edge) / w.softness)


def step_terms(m: metrics.Metrics, w: LossWeights, d_des: Array) -> dict[str, Array]:
    """The unweighted loss terms of one step's metrics (also batched: any
    leading axes; joint speeds on the last); ``d_des`` (m, docs/model.md, "The DVB target", from
    :func:`mmpt_jax.planner.system.make_system`) broadcasts against the leading axes."""
    clear = jnp.stack([getattr(m, k) for k in metrics.CLEARANCE_KEYS] + [m.target_clearance])
    # only +inf (nothing real near) is replaced: a NaN surfaces in the loss
    clear = jnp.where(clear == jnp.inf, FAR, clear)
    below = w.softness * jax.nn.softplus((w.margin - clear) / w.softness)
    live = m.robot_mask.astype(m.joint_speed.dtype)
    return {
        "tracking": m.tracking_error,
        "effort": m.dvb_effort**2 + m.base_effort**2,
        "clearance": jnp.sum(below, 0),
        "roll": m.phi**2,
        "joint_speed": jnp.sum(m.joint_speed * live, -1) / jnp.sum(live, -1),
        "target_lost": lost_term(m.target_distance, d_des, w),
    }


def step_loss(m: metrics.Metrics, w: LossWeights, d_des: Array) -> Array:
    terms = step_terms(m, w, d_des)
    return sum(getattr(w, k) * terms[k] for k in TERMS)


def env_loss(params: Params, init, key, w: LossWeights, steps: int) -> Array:
    """Mean step loss of one environment's ``steps``-step closed loop."""
    p, env0, world0, x_B0, psi_B0 = init
    state0 = rollout.start(params, env0, world0, x_B0, psi_B0)
    d_des = make_system(params, env0.robot_mask).d_des
    step = jax.checkpoint(
        lambda c, k: rollout.closed_loop_step(params, env0, c, k, False), prevent_cse=False
    )

    def body(carry, k):
        carry, out = step(carry, k)
        return carry, step_loss(out.metrics, w, d_des)

    # the world keys of rollout.rollout (and so of Runner): step i gets fold_in(key, i)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(steps))
    _, losses = jax.lax.scan(body, (state0, world0), keys)
    return jnp.mean(losses)


def batch_loss(theta, params: Params, batch, keys, w: LossWeights, space: Space, steps: int):
    """Mean loss over a batch of environments (``batch`` an Initial with a
    leading axis, its params ignored: ``params`` is shared)."""
    p = space.apply(theta, params)
    one = lambda init, key: env_loss(p, init, key, w, steps)
    return jnp.mean(jax.vmap(one)(batch, keys))


def _per_device(fn, theta, params, batch, keys, w):
    """``fn(theta, params, batch, keys, w)`` (a function of a batch whose
    outputs have a leading axis of one) on each device's slice of the batch,
    its outputs stacked over the devices (``devices.per_device``): one
    program per device, with no communication inside the closed loop. A
    ``jit`` of the whole batch on sharded inputs leaves the split to XLA,
    which puts collectives inside the loop (docs/tuning.md, "Memory and time")."""
    n = keys.shape[0]
    split = devices.per_device(fn, (False, False, True, True, False), n)
    return split(theta, params, batch, keys, w)


def _sum_loss(theta, params, batch, keys, w, space: Space, steps: int):
    """Sum of the environments' losses (one device's share of the mean)."""
    return batch_loss(theta, params, batch, keys, w, space, steps) * keys.shape[0]


@functools.partial(jax.jit, static_argnames=("space", "steps"))
def forward_loss(theta, params, batch, keys, w, space: Space, steps: int):
    """:func:`batch_loss` alone, jitted and split over the devices like
    :func:`loss_and_grad`: the forward pass the gradient's cost is measured
    against (``mmpt tune --gradient-only``)."""

    def local(theta, params, batch, keys, w):
        return _sum_loss(theta, params, batch, keys, w, space, steps)[None]

    return jnp.sum(_per_device(local, theta, params, batch, keys, w)) / keys.shape[0]


@functools.partial(jax.jit, static_argnames=("space", "steps"))
def loss_and_grad(theta, params, batch, keys, w, space: Space, steps: int):
    """(loss, d loss / d theta) of :func:`batch_loss`, one compiled program per
    (space, steps, shapes): each device differentiates the sum of its own
    environments' losses, and the sums are combined into the mean after."""

    def local(theta, params, batch, keys, w):
        value, grad = jax.value_and_grad(_sum_loss)(theta, params, batch, keys, w, space, steps)
        return value[None], grad[None]

    values, grads = _per_device(local, theta, params, batch, keys, w)
    n = keys.shape[0]
    return jnp.sum(values) / n, jnp.sum(grads, axis=0) / n
