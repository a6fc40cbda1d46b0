"""Seeded friction-scenario distributions for robust tuning (``jglocal.friction`` builds them).

The Monte Carlo distribution draws, per wheel and independently:

* a surface mixture: coefficients interpolated between two surfaces picked from ``surfaces``
  (``[road] surfaces``) with a uniform weight (dry-to-icy mixtures);
* an operating slip, a uniform fraction of that mixture's peak slip (``slip_fraction``);
* a relaxation-time multiplier, log-uniform in ``tau_scale``;

and per vehicle a longitudinal and a lateral load-transfer fraction, uniform in
``+/- load_transfer`` (loads conserved, :func:`jglocal.friction.load_transfer`).

A fraction ``named_fraction`` of the training batch is replaced by the named scenarios whose
surfaces are all listed (every wheel on each listed surface; split friction and one wheel on
ice when ice and dry concrete both are), plus any named explicitly, so they are always covered.
Held-out scenarios use another seed and no named ones.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jglocal import friction
from jglocal.friction import Burckhardt, Scenario
from tuning.config import DEFAULT_SURFACES

__all__ = ["sample_scenarios", "stack_scenarios", "named_batch", "training_scenarios",
           "heldout_scenarios", "shard_scenarios", "training_devices"]


def stack_scenarios(scenarios) -> Scenario:
    """Stack a list of scenarios into one batched scenario (leading axis)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *scenarios)


def sample_scenarios(key, count: int, cfg, F_N_static: float, num_wheels: int = 4,
                     surfaces=DEFAULT_SURFACES) -> Scenario:
    """``count`` Monte Carlo scenarios (fields ``[count, N]``) on ``surfaces``, with the ranges
    of ``cfg`` (a :class:`tuning.config.ScenarioConfig`); a pure function of ``key``."""
    table = np.array([tuple(friction.surface(s)) for s in surfaces])  # [K, 3]
    K = len(surfaces)
    k_a, k_b, k_w, k_s, k_t, k_l = jax.random.split(key, 6)
    a = jax.random.randint(k_a, (count, num_wheels), 0, K)
    b = jax.random.randint(k_b, (count, num_wheels), 0, K)
    w = jax.random.uniform(k_w, (count, num_wheels))
    table = jnp.asarray(table)
    coeffs = (1.0 - w)[..., None] * table[a] + w[..., None] * table[b]  # [count, N, 3]
    coeffs = Burckhardt(coeffs[..., 0], coeffs[..., 1], coeffs[..., 2])
    lo, hi = cfg.slip_fraction
    frac = jax.random.uniform(k_s, (count, num_wheels), minval=lo, maxval=hi)
    lam0 = frac * friction.peak_slip(coeffs)
    tlo, thi = cfg.tau_scale
    tau_scale = jnp.exp(jax.random.uniform(k_t, (count, num_wheels), minval=np.log(tlo),
                                           maxval=np.log(thi)))
    transfer = jax.random.uniform(k_l, (count, 2), minval=-cfg.load_transfer,
                                  maxval=cfg.load_transfer)
    F_N = jax.vmap(lambda t: friction.load_transfer(F_N_static, t[0], t[1]))(transfer)
    return Scenario(coeffs=coeffs, lam0=lam0, F_N=F_N, tau_scale=tau_scale)


def named_batch(cfg, F_N_static: float, surfaces=DEFAULT_SURFACES,
                extra: tuple[str, ...] = ()) -> tuple[list[str], Scenario]:
    """The named scenarios all of whose wheels stand on ``surfaces``, then those of ``extra``
    (names asked for explicitly); ``cfg`` is unused (kept for a uniform signature)."""
    named = friction.named_scenarios(F_N_static)
    listed = set(surfaces)
    keep = [k for k in named if set(friction.NAMED_SURFACES[k]) <= listed]
    keep += [k for k in extra if k not in keep]
    if not keep:
        raise ValueError(f"no named scenario stands on road.surfaces = {list(surfaces)}")
    return keep, stack_scenarios([named[k] for k in keep])


def training_scenarios(cfg, seed: int, F_N_static: float, surfaces=DEFAULT_SURFACES,
                       named: tuple[str, ...] = ()) -> Scenario:
    """The training batch on ``surfaces``: Monte Carlo draws with ``seed``, the first
    ``round(named_fraction * count)`` replaced by named scenarios (cycled; ``named`` adds
    scenarios by name)."""
    batch = sample_scenarios(jax.random.PRNGKey(seed), cfg.count, cfg, F_N_static,
                             surfaces=surfaces)
    n_named = int(round(cfg.named_fraction * cfg.count))
    if n_named == 0:
        return batch
    _, named = named_batch(cfg, F_N_static, surfaces, named)
    idx = np.arange(n_named) % named.lam0.shape[0]
    picked = jax.tree_util.tree_map(lambda x: x[idx], named)
    return jax.tree_util.tree_map(lambda x, y: x.at[:n_named].set(y), batch, picked)


def heldout_scenarios(cfg, seed: int, F_N_static: float,
                      surfaces=DEFAULT_SURFACES) -> Scenario:
    """Held-out Monte Carlo scenarios on ``surfaces``: seed ``seed + heldout_seed_offset``,
    none named."""
    return sample_scenarios(jax.random.PRNGKey(seed + cfg.heldout_seed_offset), cfg.heldout, cfg,
                            F_N_static, surfaces=surfaces)


def shard_scenarios(scenarios: Scenario, devices=None) -> Scenario:
    """Place the scenario batch across ``devices`` (default: every device of every process,
    ``jax.devices()``) along its leading axis (a 1-D mesh; parameters stay replicated and XLA
    inserts the reductions). On a cluster (docs/design.md#D18) every process holds the whole
    batch (drawn from the same seed) and fills only its own devices' shards
    (:func:`jglocal.distributed.place`); the result is a global array."""
    from jglocal import distributed

    devices = training_devices(jax.tree_util.tree_leaves(scenarios)[0].shape[0], devices)
    if len(devices) == 1:
        return scenarios
    return distributed.place(scenarios, distributed.scenario_mesh(devices))


def training_devices(count: int, devices=None) -> list:
    """The devices a batch of ``count`` training scenarios is sharded over: all of
    ``devices`` (default ``jax.devices()``) when their number divides ``count``. In one
    process, otherwise, the first ``k`` of them, ``k`` the largest divisor of ``count`` that is
    not more than their number (33 scenarios on 2 CPU devices run on 1; 30 on 4 GPUs on 3);
    on a cluster every process must take part, so there it is an error (D18)."""
    devices = list(jax.devices() if devices is None else devices)
    if count % len(devices) == 0:
        return devices
    if jax.process_count() > 1:
        raise ValueError(f"scenarios.count = {count} must be a multiple of the number of "
                         f"devices ({len(devices)} of {jax.process_count()} processes) to "
                         "shard the scenario batch")
    return devices[:max(k for k in range(1, len(devices) + 1) if count % k == 0)]
