"""Parameter pytrees, the ``paper`` nominal set, validation and override by path.

Every value here is ordinary traced data: a sweep may vary any field without
recompiling. Only :class:`SimConfig` (horizon, sample rate, substeps, recording,
precision) is static, because it fixes array shapes and dtypes.

All quantities are SI (m, s, Pa, N, V). Units of each field are listed in the
class docstrings and, machine-readably, in :data:`FIELDS`.

References:
    ../shared/MODEL.md, sections 1 to 4 (the design this module follows).
"""

from __future__ import annotations

import math
import typing
from typing import Any, NamedTuple

import numpy as np

INF = math.inf


class PlantParams(NamedTuple):
    """Valve-controlled double-rod cylinder (the truth plant or a controller's model).

    Attributes:
        A1: piston area, chamber 1 [m^2].
        A2: piston area, chamber 2 [m^2].
        m: moving mass [kg].
        Ps: supply pressure [Pa].
        Pr: return pressure [Pa].
        beta: effective bulk modulus [Pa].
        Ct: internal leakage coefficient [m^5/(N s)].
        B: viscous load coefficient [N s/m].
        V01: chamber 1 volume at mid-stroke, lines included [m^3].
        V02: chamber 2 volume at mid-stroke, lines included [m^3].
        kq: valve flow gain [m^3/(s V sqrt(Pa))].
        tau_v: servo-valve time constant [s]; 0 means an ideal valve.
        umax: valve command saturation [V].
        stroke: half stroke; |y| beyond it is a divergence [m].
        y0: initial position [m].
    """

    A1: Any = 6.409e-4
    A2: Any = 6.409e-4
    m: Any = 40.0
    Ps: Any = 7e6
    Pr: Any = 0.0
    beta: Any = 7e8
    Ct: Any = 7e-12
    B: Any = 7500.0
    V01: Any = 3e-4
    V02: Any = 3e-4
    kq: Any = 3.6e-8
    tau_v: Any = 1.0 / (2.0 * math.pi * 100.0)
    umax: Any = 10.0
    stroke: Any = 0.15
    y0: Any = 0.0


class FrictionParams(NamedTuple):
    """LuGre friction (Canudas de Wit et al. 1995).

    Attributes:
        sigma0: bristle stiffness [N/m].
        sigma1: bristle damping [N s/m].
        sigma2: viscous friction [N s/m].
        Fc: Coulomb force [N].
        Fs: static (breakaway) force [N]; Fs >= Fc.
        vs: Stribeck velocity [m/s].
        lam: Stribeck exponent [-] (2 in MODEL.md).
    """

    sigma0: Any = 1e4
    sigma1: Any = 1e2
    sigma2: Any = 70.0
    Fc: Any = 41.0
    Fs: Any = 61.5
    vs: Any = 0.01
    lam: Any = 2.0


class LoadParams(NamedTuple):
    """External load force d(t) opposing the piston (m dv = ... - d).

    Attributes:
        d0: constant force [N].
        step_amp: step force amplitude [N].
        step_time: step onset time [s].
        sin_amp: sinusoidal force amplitude [N].
        sin_freq: sinusoidal force frequency [Hz].
        sin_phase: sinusoidal force phase [rad].
        rand_std: band-limited random force, stationary standard deviation [N].
        rand_bw: band-limited random force, first-order bandwidth [Hz].
    """

    d0: Any = 0.0
    step_amp: Any = 0.0
    step_time: Any = 0.0
    sin_amp: Any = 0.0
    sin_freq: Any = 1.0
    sin_phase: Any = 0.0
    rand_std: Any = 0.0
    rand_bw: Any = 10.0


class SensorParams(NamedTuple):
    """Digital measurement chain (MODEL.md section 2). Defaults are the ``bench`` preset.

    Attributes:
        pos_quant: position quantisation step [m]; 0 disables.
        pos_noise: position white noise, standard deviation [m].
        p_noise: pressure white noise, standard deviation [Pa].
        delay: 1 for a one-sample computation delay, 0 for none [-].
        vel_filtered: 1 for velocity from a low-passed difference of measured
            position, 0 for the ideal (true) velocity [-].
        vel_cutoff: velocity low-pass cutoff [Hz].
    """

    pos_quant: Any = 1e-6
    pos_noise: Any = 0.0
    p_noise: Any = 5e3
    delay: Any = 1.0
    vel_filtered: Any = 1.0
    vel_cutoff: Any = 200.0


class Scenario(NamedTuple):
    """Reference trajectory and plant change of one experiment (MODEL.md section 4).

    The reference is ``offset + amp*sin(2 pi freq t) + amp2*sin(2 pi freq2 t)``
    (a two-tone multi-sine when amp2 != 0), with three analytic derivatives.

    Attributes:
        amp: first sine amplitude [m].
        freq: first sine frequency [Hz].
        amp2: second sine amplitude [m].
        freq2: second sine frequency [Hz].
        offset: constant offset [m].
        mass_factor: truth mass multiplier (2 for the paper's "double load";
            controllers keep their nominal mass) [-].
        settle: metrics ignore samples before this time [s].
    """

    amp: Any = 0.03
    freq: Any = 0.25
    amp2: Any = 0.0
    freq2: Any = 1.0
    offset: Any = 0.0
    mass_factor: Any = 1.0
    settle: Any = 1.0


class Params(NamedTuple):
    """The truth: plant, friction, load and sensors of one variation."""

    plant: PlantParams = PlantParams()
    friction: FrictionParams = FrictionParams()
    load: LoadParams = LoadParams()
    sensors: SensorParams = SensorParams()


class Model(NamedTuple):
    """What a model-based controller believes about the plant (nominal values)."""

    plant: PlantParams = PlantParams()
    friction: FrictionParams = FrictionParams()


class PIDGains(NamedTuple):
    """PID with filtered derivative and conditional-integration anti-windup.

    u = kp*e + ki*int(e) + kd*de_f, e = x1d - x1.

    Attributes:
        kp: proportional gain [V/m].
        ki: integral gain [V/(m s)].
        kd: derivative gain [V s/m].
        tf: derivative filter time constant [s].
    """

    kp: Any = 400.0
    ki: Any = 2000.0
    kd: Any = 0.0
    tf: Any = 0.002


class BSCGains(NamedTuple):
    """Traditional backstepping (no friction model, no adaptation).

    Attributes:
        k1: position error gain [1/s].
        k2: velocity error gain [N s/m].
        k3: force error gain [1/s].
    """

    k1: Any = 50.0
    k2: Any = 4000.0
    k3: Any = 100.0


class WFCGains(NamedTuple):
    """Integral adaptive backstepping with LuGre friction compensation (w/FC).

    Attributes:
        k1: position error gain [1/s].
        k2s1: velocity error gain, nominal part [N s/m].
        k2s2: velocity error gain, robust part [N s/m].
        k3s1: force error gain, nominal part [1/s].
        k3s2: force error gain, robust part [1/s].
        kI: integral-of-position-error gain in x2eq [1/s^2] (0: the paper's law).
        gamma1: observer gain of the sigma0-term bristle observer [-].
        gamma2: observer gain of the sigma1-term bristle observer [s].
        G1: adaptation gain for theta1 = sigma0 [(N/m)/(m^2/s) per s].
        G2: adaptation gain for theta2 = sigma1.
        G3: adaptation gain for theta3 = sigma1 + sigma2 + B.
        G4: adaptation gain for theta4 = lumped disturbance dn.
        th_lo: lower projection bound of theta1..3 as a fraction of nominal [-].
        th_hi: upper projection bound of theta1..3 as a multiple of nominal [-].
        th4_max: projection bound |theta4| <= th4_max [N].
        abs_eps: smoothing velocity of the continuous |x2| ~ sqrt(x2^2+eps^2) [m/s].
    """

    k1: Any = 50.0
    k2s1: Any = 2000.0
    k2s2: Any = 2000.0
    k3s1: Any = 50.0
    k3s2: Any = 50.0
    kI: Any = 0.0
    gamma1: Any = 0.0
    gamma2: Any = 0.0
    G1: Any = 0.0
    G2: Any = 0.0
    G3: Any = 0.0
    G4: Any = 0.0
    th_lo: Any = 0.1
    th_hi: Any = 10.0
    th4_max: Any = 500.0
    abs_eps: Any = 1e-4


GAINS_TYPES = {"pid": PIDGains, "bsc": BSCGains, "wfc": WFCGains}


class Setup(NamedTuple):
    """Everything a single closed-loop run is made of, addressable by ``GROUP.FIELD`` paths.

    ``model`` is what the model-based controllers assume (``model.plant.m`` etc.);
    the other groups are the truth.
    """

    plant: PlantParams = PlantParams()
    friction: FrictionParams = FrictionParams()
    load: LoadParams = LoadParams()
    sensors: SensorParams = SensorParams()
    scenario: Scenario = Scenario()
    model: Model = Model()
    pid: PIDGains = PIDGains()
    bsc: BSCGains = BSCGains()
    wfc: WFCGains = WFCGains()

    @property
    def params(self) -> Params:
        return Params(self.plant, self.friction, self.load, self.sensors)

    def gains(self, controller: str):
        return getattr(self, controller)


class SimConfig(NamedTuple):
    """Static settings of a run (they fix shapes and dtypes; changing them recompiles).

    Attributes:
        duration: simulated time [s].
        rate: controller sample rate [Hz].
        substeps: plant integration substeps per control sample [-].
        record_every: record one trajectory point every this many samples (0: none).
        precision: "float32" or "float64".
        checkpoint_every: for reverse-mode gradients, rematerialise the scan in blocks of
            this many samples (``jax.checkpoint``), so memory grows with
            n_steps/checkpoint_every + checkpoint_every instead of n_steps (0: off).
        stribeck_exponent: compile the Stribeck exponent in as this constant instead of
            reading ``params.friction.lam`` at run time (None). With 2.0 the curve costs one
            exponential per velocity instead of three (``exp(-r**2)`` against
            ``exp(-exp(lam log r))``). A run whose ``lam`` differs from it is flagged
            diverged with NaN metrics rather than silently simulated with the wrong curve.
            :func:`ehss_jax.simulate.specialise` sets it when every concrete ``lam`` is 2.
        noiseless: noise channels known to be zero in every run ("position", "pressure",
            "load": ``ehss_jax.simulate.NOISE_SCALES``), whose normals the loop then does not
            draw (each costs a Threefry chain and an inverse error function per sample: the
            noise was 20 % to 45 % of a closed loop's time, benchmarks/RESULTS.md, session 41).
            The runs' values are unchanged, a zero scale times a normal being zero either way,
            up to the last bits a differently fused program can round otherwise (the Monte
            Carlo's float32 rows were bit-identical; one float64 probe moved in its 11th digit).
            A run whose scale is not zero on such a channel is flagged diverged with NaN metrics.
    """

    duration: float = 8.0
    rate: float = 1000.0
    substeps: int = 10
    record_every: int = 0
    precision: str = "float64"
    checkpoint_every: int = 0
    stribeck_exponent: float | None = None
    noiseless: tuple = ()

    @property
    def n_steps(self) -> int:
        return int(round(self.duration * self.rate))


# --- presets ---------------------------------------------------------------

SENSOR_PRESETS = {
    "bench": SensorParams(),
    "clean": SensorParams(pos_quant=0.0, pos_noise=0.0, p_noise=0.0, delay=0.0, vel_filtered=0.0),
}


# --- validation ------------------------------------------------------------


class FieldSpec(NamedTuple):
    unit: str
    lo: float
    hi: float
    lo_open: bool = False  # True: value must be > lo
    hi_open: bool = False


def _f(unit, lo=-INF, hi=INF, lo_open=False, hi_open=False):
    return FieldSpec(unit, lo, hi, lo_open, hi_open)


_POS = dict(lo=0.0, lo_open=True)
_NONNEG = dict(lo=0.0)

FIELDS: dict[str, dict[str, FieldSpec]] = {
    "plant": {
        "A1": _f("m^2", **_POS), "A2": _f("m^2", **_POS), "m": _f("kg", **_POS),
        "Ps": _f("Pa", **_POS), "Pr": _f("Pa", **_NONNEG), "beta": _f("Pa", **_POS),
        "Ct": _f("m^5/(N s)", **_NONNEG), "B": _f("N s/m", **_NONNEG),
        "V01": _f("m^3", **_POS), "V02": _f("m^3", **_POS), "kq": _f("m^3/(s V sqrt(Pa))", **_POS),
        "tau_v": _f("s", **_NONNEG), "umax": _f("V", **_POS), "stroke": _f("m", **_POS),
        "y0": _f("m"),
    },
    "friction": {
        "sigma0": _f("N/m", **_POS), "sigma1": _f("N s/m", **_NONNEG), "sigma2": _f("N s/m", **_NONNEG),
        "Fc": _f("N", **_NONNEG), "Fs": _f("N", **_NONNEG), "vs": _f("m/s", **_POS),
        "lam": _f("-", lo=0.5, hi=10.0),
    },
    "load": {
        "d0": _f("N"), "step_amp": _f("N"), "step_time": _f("s", **_NONNEG), "sin_amp": _f("N"),
        "sin_freq": _f("Hz", **_NONNEG), "sin_phase": _f("rad"), "rand_std": _f("N", **_NONNEG),
        "rand_bw": _f("Hz", **_POS),
    },
    "sensors": {
        "pos_quant": _f("m", **_NONNEG), "pos_noise": _f("m", **_NONNEG), "p_noise": _f("Pa", **_NONNEG),
        "delay": _f("-", lo=0.0, hi=1.0), "vel_filtered": _f("-", lo=0.0, hi=1.0),
        "vel_cutoff": _f("Hz", **_POS),
    },
    "scenario": {
        "amp": _f("m"), "freq": _f("Hz", **_NONNEG), "amp2": _f("m"), "freq2": _f("Hz", **_NONNEG),
        "offset": _f("m"), "mass_factor": _f("-", **_POS), "settle": _f("s", **_NONNEG),
    },
    # negative gains would turn the feedback into positive feedback: not a design, a sign error
    "pid": {"kp": _f("V/m", **_NONNEG), "ki": _f("V/(m s)", **_NONNEG), "kd": _f("V s/m", **_NONNEG),
            "tf": _f("s", **_NONNEG)},
    "bsc": {"k1": _f("1/s", **_POS), "k2": _f("N s/m", **_NONNEG), "k3": _f("1/s", **_POS)},
    "wfc": {
        "k1": _f("1/s", **_POS), "k2s1": _f("N s/m", **_NONNEG), "k2s2": _f("N s/m", **_NONNEG),
        "k3s1": _f("1/s", **_NONNEG), "k3s2": _f("1/s", **_NONNEG), "kI": _f("1/s^2", **_NONNEG),
        "gamma1": _f("-", **_NONNEG), "gamma2": _f("-", **_NONNEG),
        "G1": _f("-", **_NONNEG), "G2": _f("-", **_NONNEG), "G3": _f("-", **_NONNEG), "G4": _f("-", **_NONNEG),
        "th_lo": _f("-", lo=0.0, hi=1.0), "th_hi": _f("-", lo=1.0), "th4_max": _f("N", **_NONNEG),
        "abs_eps": _f("m/s", **_POS),
    },
}
FIELDS["model.plant"] = FIELDS["plant"]
FIELDS["model.friction"] = FIELDS["friction"]


class ParamError(ValueError):
    """A parameter path or value is not allowed; the message names the field."""


def _range_text(s: FieldSpec) -> str:
    lo = "-inf" if s.lo == -INF else f"{s.lo:g}"
    hi = "inf" if s.hi == INF else f"{s.hi:g}"
    return f"{'(' if s.lo_open else '['}{lo}, {hi}{')' if s.hi_open or s.hi == INF else ']'}"


def check_value(path: str, value) -> None:
    """Raise :class:`ParamError` if ``value`` (a number or an array) is outside the allowed range of ``path``."""
    group, _, name = path.rpartition(".")
    spec = FIELDS.get(group, {}).get(name)
    if spec is None:
        raise ParamError(f"unknown field '{path}'")
    v = np.asarray(value, dtype=float)
    ok = np.isfinite(v)  # infinities and NaN are never physical here
    ok &= (v > spec.lo) if spec.lo_open else (v >= spec.lo)
    ok &= (v < spec.hi) if spec.hi_open else (v <= spec.hi)
    if not np.all(ok):
        bad = v[~ok].flat[0] if v.ndim else value
        shown = bad.item() if hasattr(bad, "item") else bad
        raise ParamError(f"{path} = {shown!r} is out of range: allowed {_range_text(spec)} {spec.unit}")


def check_setup(setup: Setup) -> None:
    """Validate every field of ``setup`` and the cross-field constraints.

    Raises:
        ParamError: naming the first offending field and its allowed range.
    """
    for path, value in flatten(setup).items():
        check_value(path, value)
    for prefix, fr, pl in (("", setup.friction, setup.plant), ("model.", setup.model.friction, setup.model.plant)):
        if np.any(np.asarray(fr.Fs) < np.asarray(fr.Fc)):
            raise ParamError(
                f"{prefix}friction.Fs = {fr.Fs!r} is below {prefix}friction.Fc = {fr.Fc!r}: allowed Fs >= Fc [N]"
            )
        if np.any(np.asarray(pl.Pr) >= np.asarray(pl.Ps)):
            raise ParamError(f"{prefix}plant.Pr = {pl.Pr!r} must be below {prefix}plant.Ps = {pl.Ps!r} [Pa]")
        if prefix == "":
            if np.any(np.asarray(pl.A1) * np.asarray(pl.stroke) >= np.asarray(pl.V01)) or np.any(
                np.asarray(pl.A2) * np.asarray(pl.stroke) >= np.asarray(pl.V02)
            ):
                raise ParamError(
                    "plant.stroke is too long for the chamber volumes: need A1*stroke < V01 and A2*stroke < V02"
                )
            if np.any(np.abs(np.asarray(pl.y0)) >= np.asarray(pl.stroke)):
                raise ParamError(f"plant.y0 = {pl.y0!r} must lie inside the stroke (|y0| < plant.stroke)")
            sc = setup.scenario
            off, amp, amp2, stroke = np.broadcast_arrays(*(np.asarray(x, float) for x in
                                                           (sc.offset, sc.amp, sc.amp2, pl.stroke)))
            reach = np.abs(off) + np.abs(amp) + np.abs(amp2)
            if np.any(reach >= stroke):
                i = int(np.argmax(reach - stroke))  # the worst variation
                raise ParamError(f"scenario.amp = {amp.flat[i]!r}: the reference reaches |offset| + |amp| + |amp2| "
                                 f"= {reach.flat[i]:g} m, outside the stroke plant.stroke = {stroke.flat[i]:g} m: "
                                 "allowed |offset| + |amp| + |amp2| < plant.stroke")


# --- paths -----------------------------------------------------------------


def flatten(tree: NamedTuple, prefix: str = "") -> dict[str, Any]:
    """``{"plant.m": 40.0, ...}`` for a (nested) NamedTuple of leaves."""
    out: dict[str, Any] = {}
    for name, value in zip(tree._fields, tree):
        path = f"{prefix}{name}"
        if isinstance(value, tuple) and hasattr(value, "_fields"):
            out.update(flatten(value, path + "."))
        else:
            out[path] = value
    return out


def _all_paths(tree) -> list[str]:
    return list(flatten(tree).keys())


def suggest(path: str, candidates: typing.Iterable[str]) -> str:
    import difflib

    close = difflib.get_close_matches(path, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def replace_path(tree, path: str, value):
    """Return ``tree`` with the leaf at dotted ``path`` replaced by ``value``.

    Raises:
        ParamError: if the path does not name a leaf of ``tree``.
    """
    head, _, rest = path.partition(".")
    fields = getattr(tree, "_fields", ())
    if head not in fields:
        raise ParamError(f"unknown field '{path}'{suggest(path, _all_paths(tree))}")
    child = getattr(tree, head)
    if rest:
        if not hasattr(child, "_fields"):
            raise ParamError(f"unknown field '{path}': '{head}' is a value, not a group")
        try:
            return tree._replace(**{head: replace_path(child, rest, value)})
        except ParamError:
            raise ParamError(f"unknown field '{path}'{suggest(path, _all_paths(tree))}") from None
    if hasattr(child, "_fields"):
        raise ParamError(f"'{path}' is a group; name one of its fields, e.g. '{path}.{child._fields[0]}'")
    return tree._replace(**{head: value})


def expand_set_files(assignments: typing.Iterable[str]) -> list[str]:
    """``--set`` items with every ``@FILE.json`` replaced by the file's assignments, in place.

    The file is JSON with a ``"set"`` object ``{"GROUP.FIELD": value}`` (what ``ehss identify``
    writes as identified.json) or is itself such an object. Later items override earlier ones.
    """
    import json
    from pathlib import Path

    out = []
    for item in assignments:
        if not item.strip().startswith("@"):
            out.append(item)
            continue
        path = item.strip()[1:]
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ParamError(f"--set @{path}: the file does not exist") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ParamError(f"--set @{path}: not a readable JSON file ({exc})") from None
        values = data.get("set", data) if isinstance(data, dict) else None
        if not isinstance(values, dict) or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                                    for v in values.values()):
            raise ParamError(f"--set @{path}: expected a JSON object of GROUP.FIELD: number, or one under \"set\"")
        out += [f"{k}={v!r}" for k, v in values.items()]
    return out


def apply_overrides(setup: Setup, assignments: typing.Iterable[str]) -> Setup:
    """Apply ``GROUP.FIELD=VALUE`` strings (the CLI's ``--set``) and validate the result.

    An item ``@FILE.json`` stands for the assignments in that file (:func:`expand_set_files`).

    Raises:
        ParamError: unknown field (with a did-you-mean hint), non-numeric or out-of-range value.
    """
    for item in expand_set_files(assignments):
        path, eq, text = item.partition("=")
        path = path.strip()
        if not eq or not path:
            raise ParamError(f"--set expects GROUP.FIELD=VALUE, got '{item}'")
        replace_path(setup, path, 0.0)  # validates the path before the value
        try:
            value = float(text)
        except ValueError:
            raise ParamError(f"{path} = '{text}' is not a number") from None
        check_value(path, value)
        setup = replace_path(setup, path, value)
    check_setup(setup)
    return setup


def cast(tree, dtype):
    """Cast every leaf of a pytree to ``dtype`` (a numpy/jax float dtype)."""
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), tree)
