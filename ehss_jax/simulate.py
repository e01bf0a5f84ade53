"""The closed loop under ``lax.scan``: one pure function from inputs to metrics.

``simulate(controller, gains, params, scenario, key, config, model)`` runs the
digital loop of MODEL.md section 2 at ``config.rate`` with ``config.substeps``
plant steps per sample, accumulating the metrics inside the scan. It jits, vmaps
over any leading batch of its array inputs (gains, parameters, scenarios, keys,
model) and differentiates with respect to the gains.

Per sample k (t = k/rate):
    1. draw four normals from (key, k) (:mod:`ehss_jax.noise`); measure (quantise, noise, velocity filter);
    2. reference and its derivatives at t; controller step -> command u_k;
    3. applied command u_k, or u_{k-1} with the one-sample delay; saturate;
    4. accumulate metrics of e = x1d(t) - y(t) once t >= settle;
    5. integrate the plant over the sample with the command held (ZOH).
A run whose state becomes non-finite or leaves the stroke is frozen from then on and
flagged; its metrics are NaN. The scan never stops, so batches stay rectangular.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _retarget
from .model import metrics as met
from .model import noise as noise_mod
from .model import plant as plant_mod
from .model import sensors as sens
from .model.controllers import CONTROLLERS
from .model.params import Model, Params, Scenario, SimConfig, cast
from .model.references import reference

TWO_PI = 2.0 * jnp.pi

# Bumped whenever the engine's numbers change for the same inputs, so that a dataset's rows never
# mix two integrators (a resume across revisions is refused: experiments.store.mismatch).
# 1: through session 32; 2: the plant's RK stages see pressures clipped to [0, Ps] (d161f82),
# which moves every row whose chambers reach a rail; 3: the four RK stages as one loop (session
# 46), the same scheme rounded otherwise, which moves float32 rows by about 1e-5 of their RMSE
# (chaotic ones by up to a few %).
ENGINE_REVISION = 3

# The noise each of the loop's four normals drives, and the parameter that scales it
# (``SimConfig.noiseless`` names channels known to be zero, whose normals are not drawn).
NOISE_SCALES = {"position": "sensors.pos_noise", "pressure": "sensors.p_noise", "load": "load.rand_std"}
_NORMAL_CHANNELS = ("position", "pressure", "pressure", "load")

# XLA's CPU loops over a block's rows step by two 512-bit vectors (32 float32 or 16 float64
# rows) and run what is left over one row at a time, each row as dear as a whole step: a block
# of 14 float64 rows ran 2.5x slower than one of 16 (benchmarks/RESULTS.md, session 44).
VECTOR_BYTES = 128


def vector_rows(dtype) -> int:
    """The rows per block that XLA's CPU loops run with no row-at-a-time remainder, for ``dtype``."""
    return VECTOR_BYTES // np.dtype(dtype).itemsize


TRAJ_FIELDS = ("t", "x1d", "y", "e", "u", "u_applied", "v", "P1", "P2", "z", "xv", "x2_meas")


class Result(NamedTuple):
    """Output of :func:`simulate`: metrics and, when recorded, a decimated trajectory.

    ``trajectory`` is an array (n_points, len(TRAJ_FIELDS)) or None.
    """

    metrics: met.Metrics
    trajectory: Any = None


# aux layout: previous command, previous measured position, filtered velocity,
# random load force, diverged flag, divergence time.
_U_PREV, _YM_PREV, _VF, _DRAND, _DIV, _TDIV = range(6)


def dtype_of(config: SimConfig):
    if config.precision == "float64":
        if not jax.config.read("jax_enable_x64"):
            raise RuntimeError(
                "precision float64 needs jax_enable_x64 set before any array is made: "
                "call ehss_jax.enable_x64() at start-up (the CLI does this for --precision float64)"
            )
        return jnp.float64
    if config.precision == "float32":
        return jnp.float32
    raise ValueError(f"precision must be 'float32' or 'float64', got {config.precision!r}")


def control_sample(ctrl, x, cs, ym_prev, vf_prev, u_prev, noise, t, gains, params: Params, scenario: Scenario,
                   model: Model, T):
    """One control sample up to the valve: measure, reference, controller step, delay.

    The loop's own code for steps 1 to 3 of the module docstring, also linearised by
    :mod:`ehss_jax.stability`. Returns ``(meas, ym, vf, ref, cs_new, u, u_ok, u_applied)``:
    ``u`` is the command (0 where the controller gave a non-finite one, flagged by
    ``u_ok``) and ``u_applied`` the one the valve receives this sample, before saturation.
    """
    s = params.sensors
    meas, ym, vf = sens.measure(x, ym_prev, vf_prev, noise, s, T)
    ref = reference(t, scenario)
    cs_new, u = ctrl.step(cs, meas, ref, gains, model, T)
    u_ok = jnp.isfinite(u)
    u = jnp.where(u_ok, u, 0.0)
    u_app = jnp.where(s.delay > 0.5, u_prev, u)
    return meas, ym, vf, ref, cs_new, u, u_ok, u_app


def simulate(controller: str, gains, params: Params, scenario: Scenario, key, config: SimConfig = SimConfig(),
             model: Model | None = None, substeps=None, window=None) -> Result:
    """Run one closed-loop experiment.

    Args:
        controller: "pid", "bsc" or "wfc" (static).
        gains: the controller's gains pytree (PIDGains, BSCGains or WFCGains).
        params: truth plant, friction, load and sensors.
        scenario: reference and plant change.
        key: a ``jax.random`` key (threefry); the noise of sample k is a function of (key, k).
        config: static settings (horizon, rate, substeps, recording, precision).
        model: the controller's nominal model; defaults to the ``paper`` set.
        substeps: optionally, the substep count as a runtime int32 (traced) instead of
            ``config.substeps``: one compiled program then runs any count (the batched
            evaluator's way; the accuracy check compares counts with it). Its substep loop
            is not reverse-differentiable; forward mode works.
        window: optionally, truncate the loop's sensitivities to windows of this many
            samples (a runtime int; None: the whole horizon). At the start of each window
            the plant, controller and sensor states are ``lax.stop_gradient``-ed, so a
            derivative of the metrics sums, window by window, the gains' effect on the error
            from that window's forward start state. Values are unchanged. A loop near
            instability amplifies a tangent like exp(growth * t); the window bounds t, which
            keeps its gradient finite and informative (``ehss_jax.experiments.tune``).

    Returns:
        :class:`Result` with :class:`metrics.Metrics` and the optional trajectory.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; allowed: {', '.join(CONTROLLERS)}")
    ctrl = CONTROLLERS[controller]
    dtype = dtype_of(config)
    model = Model() if model is None else model
    gains, params, scenario, model = cast((gains, params, scenario, model), dtype)

    n_steps = config.n_steps
    T = 1.0 / config.rate
    h = T / (config.substeps if substeps is None else jnp.asarray(substeps).astype(dtype))
    p = params.plant
    m_true = p.m * scenario.mass_factor
    a_rand = jnp.exp(-TWO_PI * params.load.rand_bw * T)
    b_rand = jnp.sqrt(1.0 - a_rand * a_rand) * params.load.rand_std

    x0 = plant_mod.initial_state(params, dtype)
    lam_static = config.stribeck_exponent
    if lam_static is not None:
        # a run whose lam is not the compiled-in exponent must not pass for a valid one
        x0 = jnp.where(params.friction.lam == lam_static, x0, jnp.nan)
    unknown = set(config.noiseless) - set(NOISE_SCALES)
    if unknown:
        raise ValueError(f"noiseless: unknown channel(s) {', '.join(sorted(unknown))}; allowed: {', '.join(NOISE_SCALES)}")
    for ch in config.noiseless:
        group, field = NOISE_SCALES[ch].split(".")
        # a run with this noise, simulated without it, must not pass for a valid one
        x0 = jnp.where(getattr(getattr(params, group), field) == 0, x0, jnp.nan)
    need = tuple(ch not in config.noiseless for ch in _NORMAL_CHANNELS)
    coef = plant_mod.coefficients(params, m_true, jnp.asarray(h, dtype), lam=lam_static)
    cs0 = ctrl.init(gains, model, dtype)
    aux0 = jnp.zeros(6, dtype=dtype).at[_YM_PREV].set(x0[0])
    acc0 = met.init(dtype)

    def body(carry, k):
        # Each state component crosses the loop as its own value and is stacked only here, where
        # the laws take arrays: under vmap a carried (rows, 6) array is row-major, so every fusion
        # that reads one component reads it with a stride across the rows, and the (rows, 6) aux
        # array's divergence flag is read by most of them. Carried apart, every component is one
        # contiguous (rows,) array: the same bits, and the Monte Carlo's 2560-row blocks ran 1.3x
        # (PID), 1.2x (BSC) and 1.1x (w/FC) faster (benchmarks/RESULTS.md, session 44).
        (x, cs, aux, acc), noise32 = (jnp.stack(c) for c in carry[:4]), carry[4]
        diverged = aux[_DIV] > 0.5
        t = k.astype(dtype) * T
        # Drawn in float32 whatever the precision, so float32 and float64 runs see the same noise.
        noise = tuple(w.astype(dtype) for w in noise32)
        # The next sample's noise, computed here and carried: a value that crosses the loop is
        # stored once, whereas XLA fuses the 20 integer rounds into every consumer of the
        # normals (9 copies of them, 2x slower closed loop, when drawn and used in one step).
        noise32_next = noise_mod.normals4(key, k + 1, need)
        meas, ym, vf, ref, cs_new, u, u_ok, u_app = control_sample(
            ctrl, x, cs, aux[_YM_PREV], aux[_VF], aux[_U_PREV], noise, t, gains, params, scenario, model, T)
        us = jnp.clip(u_app, -p.umax, p.umax)
        d_rand = a_rand * aux[_DRAND] + b_rand * noise[3]

        e = ref[0] - x[0]
        # the estimates in force this sample: those the controller just used
        bound = None if ctrl.at_bound is None else ctrl.at_bound(cs, gains, model)
        acc = met.update(acc, e, u, p.umax, (t >= scenario.settle) & ~diverged, bound, du=u - aux[_U_PREV])

        # Kept rolled: unrolling the substeps compiled 6x slower (30 s vs 5 s for a
        # gradient) for no measurable run-time gain on the CPU. One substep runs on a trip
        # count XLA cannot fold (k >= 0), so that XLA keeps it in its own loop (see advance).
        if substeps is not None:
            x_new = plant_mod.advance_runtime(x, us, t, d_rand, coef, substeps)
        else:
            trip = jnp.minimum(k, 0) + 1 if config.substeps == 1 else None
            x_new = plant_mod.advance(x, us, t, d_rand, coef, config.substeps, trip)
        bad = (~jnp.all(jnp.isfinite(x_new))) | (jnp.abs(x_new[0]) > p.stroke) | (~u_ok)
        bad = bad | (~jnp.all(jnp.isfinite(cs_new)))
        newly = bad & ~diverged
        div = diverged | bad
        x_next = jnp.where(div, x, x_new)
        cs_next = jnp.where(div, cs, cs_new)
        aux_next = jnp.stack([
            u, ym, vf, d_rand, div.astype(dtype), jnp.where(newly, t + T, aux[_TDIV]),
        ])
        rec = None
        if config.record_every:
            rec = jnp.stack([t, ref[0], x[0], e, u, us, x[1], x[2], x[3], x[4], x[5], meas[1]])
        return (*(_apart(a) for a in (x_next, cs_next, aux_next, acc)), noise32_next), rec

    carry0 = ((*(_apart(a) for a in (x0, cs0, aux0, acc0)), noise_mod.normals4(key, 0, need)), jnp.int32(0))

    # The sample counter is carried rather than scanned over, so nothing in the program grows
    # with the horizon when no trajectory is recorded (an arange of n_steps would).
    def step(carry, _):
        inner, k = carry
        inner, rec = body(inner, k)
        return (inner, k + 1), rec

    if window is not None:
        W = jnp.maximum(jnp.asarray(window, jnp.int32), 1)
        inner_step = step

        def step(carry, _):  # noqa: F811  (wraps the step above)
            (x, cs, aux, acc, noise32), k = carry
            # the accumulated metrics keep their tangents; the states restart theirs
            cut = ((k % W) == 0) & (k > 0)  # a window >= the horizon cuts nothing
            frozen = jax.lax.stop_gradient((x, cs, aux))
            x, cs, aux = jax.tree_util.tree_map(lambda a, b: jnp.where(cut, a, b), frozen, (x, cs, aux))
            return inner_step(((x, cs, aux, acc, noise32), k), None)

    R = config.record_every
    if R:
        if n_steps % R:
            raise ValueError(f"record_every = {R} must divide the number of samples {n_steps}")

        def block(carry, _):
            carry, recs = jax.lax.scan(step, carry, None, length=R)
            return carry, recs[0]

        carry, traj = jax.lax.scan(block, carry0, None, length=n_steps // R)
    elif config.checkpoint_every:
        K = config.checkpoint_every
        if n_steps % K:
            raise ValueError(f"checkpoint_every = {K} must divide the number of samples {n_steps}")

        @jax.checkpoint
        def segment(carry, _):
            return jax.lax.scan(step, carry, None, length=K)[0], None

        carry, traj = jax.lax.scan(segment, carry0, None, length=n_steps // K)
    else:
        carry, traj = jax.lax.scan(step, carry0, None, length=n_steps)
    carry = carry[0]
    aux, acc = jnp.stack(carry[2]), jnp.stack(carry[3])
    return Result(met.finalize(acc, aux[_DIV] > 0.5, aux[_TDIV], estimates=ctrl.at_bound is not None), traj)


def _apart(a):
    """A 1-d array as the tuple of its entries (the loop's carried form; see ``simulate``'s body)."""
    return tuple(a[i] for i in range(a.shape[0]))


def specialise(config: SimConfig, params: Params) -> SimConfig:
    """``config`` with the Stribeck exponent compiled in when every concrete ``lam`` is 2.

    The batch entry points call this on host-side parameters before compiling. It changes
    nothing for traced parameters, for a config that already fixes the exponent, or when
    any ``lam`` differs from 2 (those runs keep the general ``exp(lam log r)`` power).
    """
    if config.stribeck_exponent is not None:
        return config
    lam = params.friction.lam
    if isinstance(lam, jax.core.Tracer):
        return config
    vals = np.asarray(lam)
    if vals.size and np.all(vals == 2.0):
        return config._replace(stribeck_exponent=2.0)
    return config


@functools.partial(jax.jit, static_argnames=("controller", "config"))
def _simulate_jit(controller, gains, params, scenario, key, config, model):
    return simulate(controller, gains, params, scenario, key, config, model)


def simulate_jit(controller, gains, params, scenario, key, config=SimConfig(), model=None):
    """:func:`simulate` under ``jax.jit`` (controller and config static; see :func:`specialise`)."""
    return _simulate_jit(controller, gains, params, scenario, key, specialise(config, params), model)


# --- the batched evaluator -----------------------------------------------------------------


def row_key(seed, sample_id, scenario_index):
    """The noise key of one row: ``fold_in(fold_in(key(seed), sample_id), scenario_index)``.

    The one key scheme of every entry point (sweep, table, tune, gain search, simulate):
    a row's noise depends on its identity only, never on its chunk, block, device or
    process, and the controllers see the same noise on the same plant and scenario.
    """
    return jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), sample_id), scenario_index)


def batched(controller: str, config: SimConfig, batch, keys, substeps=None, window=None) -> Result:
    """:func:`simulate` vmapped over rows: the one vmap of the package.

    Args:
        batch: ``(gains, params, scenario, model)``; every leaf with a leading axis is a
            column with one entry per row, a 0-d leaf is shared by every row (a runtime
            scalar rather than a column in every loop fusion).
        keys: one key per row.
        substeps: optional runtime substep count shared by every row (see :func:`simulate`).
        window: optional runtime sensitivity window shared by every row (see :func:`simulate`).
    """
    axes = jax.tree_util.tree_map(lambda x: 0 if jnp.ndim(x) else None, batch)

    def one(b, key):
        gains, params, scenario, model = b
        return simulate(controller, gains, params, scenario, key, config, model, substeps, window)

    return jax.vmap(one, in_axes=(axes, 0))(batch, keys)


def evaluate(controller: str, config: SimConfig, batch, sample_ids, scenario_ids, seed, substeps=None,
             window=None) -> Result:
    """Rows to results: the batched evaluator that sweep, table, tune and gain search share.

    Pure and traceable (tune differentiates through it, with ``substeps`` None so that the
    count is ``config.substeps``); each row's key is :func:`row_key` of
    ``(seed, sample_id, scenario_index)``.
    """
    keys = jax.vmap(lambda s, c: row_key(seed, s, c))(sample_ids, scenario_ids)
    return batched(controller, config, batch, keys, substeps, window)


@functools.partial(jax.jit, static_argnames=("controller", "config"))
def _block_program(controller, config, batch, sample_ids, scenario_ids, seed, substeps):
    return evaluate(controller, config, batch, sample_ids, scenario_ids, seed, substeps)


def block_program(controller, config, batch, sample_ids, scenario_ids, seed):
    """:func:`evaluate` compiled for one block of rows, with ``config.substeps`` a runtime value.

    Every row of a sweep is computed by this one program on one fixed block shape, on
    whichever local device its block was placed. XLA's CPU code rounds differently for
    different vector shapes, for different loop positions of the same shape, and for a
    program partitioned over several devices by SPMD or replicated by pmap (all seen
    here: float32 RMSEs differing by 1e-5 to 2e-3, amplified by the position quantiser;
    one ``shard_map`` executable for two devices rounds unlike the same program on one).
    Placing whole blocks on devices, rather than partitioning one program across them,
    keeps rows bit-identical whatever the chunk size, device count or process count.

    The substep count is passed at run time, so one executable per (controller, block
    shape, device) serves every count: the accuracy check's probes at n and 8n
    substeps and the sweep after it compile nothing more, and the persistent compilation
    cache serves any count.
    """
    return _block_program(controller, config._replace(substeps=None), batch, sample_ids, scenario_ids, seed,
                          np.int32(config.substeps))


def run_blocks(controller, config, batch, sample_ids, scenario_ids, seed, block, devices=None,
               compiler_options: tuple = (), uniform=None) -> Result:
    """:func:`evaluate` on a host-side batch of rows, block by block on the local devices (numpy out).

    Args:
        controller: "pid", "bsc" or "wfc".
        config: the runs' SimConfig.
        batch: ``(gains, params, scenario, model)``; each leaf is a column with one entry per
            row, or a 0-d array shared by every row. The row count must be a multiple of
            ``block``.
        sample_ids, scenario_ids: int32 row identities (they seed each row's noise).
        seed: the noise seed.
        block: rows per block program.
        devices: where the blocks go (default: every local device).
        compiler_options: ``(name, value)`` pairs of XLA options for the block program's
            compile (:func:`_retarget.executable`); a program compiled with other options is
            another program, whose rows may round differently.
        uniform: None, or a pytree of bools shaped like ``batch``: a True leaf is a column
            that holds one value within every block, and each block gets that value as a 0-d
            array. A value shared by a block's rows is then computed once per sample rather than
            once per row (the scenario's reference: up to half of a Monte Carlo block's
            time). The caller decides it from the rows' structure; a column that is not
            constant within a block is refused (``ValueError``).

    Blocks go round-robin to the devices; dispatch is asynchronous, so the devices compute
    concurrently while this loop places the next blocks. The block program is compiled once
    (for the first device) and loaded onto the others (:mod:`ehss_jax._retarget`).
    """
    return gather(dispatch_blocks(controller, config, batch, sample_ids, scenario_ids, seed, block, devices,
                                  compiler_options, uniform))


def dispatch_blocks(controller, config, batch, sample_ids, scenario_ids, seed, block, devices=None,
                    compiler_options: tuple = (), uniform=None) -> list:
    """:func:`run_blocks` up to the dispatch: the blocks' results as device arrays, still being
    computed. :func:`gather` waits for them. A caller that dispatches the next rows before it
    gathers these keeps the devices busy while it processes them on the host (the sweep)."""
    devices = jax.local_devices() if devices is None else devices
    static, blocks = _blocks(controller, config, batch, sample_ids, scenario_ids, seed, block, devices,
                             uniform=uniform)
    return [_retarget.executable(_block_program, static, args, dev, compiler_options)(*args) for args, dev in blocks]


def gather(outs: list) -> Result:
    """The rows of :func:`dispatch_blocks`' blocks, in order, as one numpy :class:`Result`."""
    return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *outs)


def _blocks(controller, config, batch, sample_ids, scenario_ids, seed, block, devices, first_only=False,
            uniform=None):
    """The block program's static arguments and, per block, its placed arguments and device."""
    placements = [jax.sharding.SingleDeviceSharding(d) for d in devices]
    # Cast on the host, as simulate's own cast would (numpy and XLA both round to nearest
    # even, so the rows are bit-identical): a float32 program fed float64 leaves compiles one
    # convert fusion per leaf (w/FC: 45 of its 225 fusions, 8 % of its compile time).
    dtype = dtype_of(config)
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), batch)
    n = len(sample_ids)
    if n % block:
        raise ValueError(f"rows ({n}) must be a multiple of block ({block})")
    static = (controller, config._replace(substeps=None))
    if uniform is None:
        uniform = jax.tree_util.tree_map(lambda _: False, batch)

    def rows_of(x, u, b0):
        if not x.ndim:
            return x
        if u:
            if not np.array_equal(x[b0:b0 + block], np.broadcast_to(x[b0], (block,)), equal_nan=True):
                raise ValueError(f"a column passed as uniform varies within the block of rows [{b0}, {b0 + block})")
            return x[b0]
        return x[b0:b0 + block]

    out = []
    for j, b0 in enumerate(range(0, block if first_only else n, block)):
        part = (jax.tree_util.tree_map(lambda x, u: rows_of(x, u, b0), batch, uniform), sample_ids[b0:b0 + block],
                scenario_ids[b0:b0 + block])
        args = (*jax.device_put(part, placements[j % len(placements)]), seed, np.int32(config.substeps))
        out.append((args, devices[j % len(devices)]))
    return static, out


def compile_ahead(controller, config, batch, sample_ids, scenario_ids, seed, block, devices=None,
                  compiler_options: tuple = (), uniform=None) -> None:
    """Compile the block program that :func:`run_blocks` with these arguments will run, now.

    For a helper thread: XLA compiles a program on about one core, so a caller that compiles
    the next program while the current one computes (or compiles) fills an idle core. A later
    :func:`run_blocks` finds the executable, or waits for it while it is being compiled.
    ``config.substeps`` may be any count (it is a runtime value of the program)."""
    devices = jax.local_devices() if devices is None else devices
    static, ((args, dev),) = _blocks(controller, config, batch, sample_ids, scenario_ids, seed, block, devices,
                                     first_only=True, uniform=uniform)
    _retarget.executable(_block_program, static, args, dev, compiler_options)


@functools.partial(jax.jit, static_argnames=("controller", "config"))
def _simulate_batch(controller, gains, params, scenario, keys, config, model):
    return batched(controller, config, (gains, params, scenario, Model() if model is None else model), keys)


def simulate_batch(controller, gains, params, scenario, keys, config=SimConfig(), model=None):
    """:func:`simulate` vmapped over a leading batch axis, jitted, with keys of your own.

    Every leaf with a leading axis is mapped over it; scalar leaves are shared by the
    whole batch (so a nominal ``model`` or fixed gains need not be broadcast).
    ``keys`` must be batched. The config is passed through :func:`specialise` first.
    For rows identified by (sample, scenario) use :func:`evaluate` / :func:`run_blocks`.
    """
    return _simulate_batch(controller, gains, params, scenario, keys, specialise(config, params), model)


def broadcast_batch(tree, n: int, dtype=None):
    """Give every leaf of ``tree`` a leading axis of size n (scalars are repeated)."""
    def bc(x):
        x = jnp.asarray(x, dtype=dtype)
        if x.ndim and x.shape[0] == n:
            return x
        return jnp.broadcast_to(x, (n,) + x.shape)

    return jax.tree_util.tree_map(bc, tree)
