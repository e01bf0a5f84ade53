"""ehss-jax: vectorised closed-loop simulation of electro-hydraulic servo position control.

Public surface: parameter pytrees (:mod:`ehss_jax.model.params`), the pure closed-loop
function :func:`simulate`, the batched evaluator and its jitted forms, the paper's
scenarios, and the three controllers.

Importing the package changes no global state. For the sweep engine's throughput on a
multi-core CPU call :func:`configure_cpu` before the first JAX computation (the ``ehss``
command does).
"""

from ._platform import configure_cpu, enable_x64, use_compilation_cache
from ._version import __version__  # noqa: F401  (the package version)


from .model.controllers import CONTROLLERS, LABELS
from .model.metrics import Metrics
from .model.params import (
    BSCGains,
    FrictionParams,
    LoadParams,
    Model,
    Params,
    PIDGains,
    PlantParams,
    Scenario,
    SensorParams,
    Setup,
    SimConfig,
    WFCGains,
    SENSOR_PRESETS,
)
from .experiments.gains import paper
from .model.scenarios import PAPER_TABLE2, SCENARIOS
from .simulate import Result, broadcast_batch, simulate, simulate_batch, simulate_jit

__all__ = [
    "BSCGains", "CONTROLLERS", "configure_cpu", "FrictionParams", "LABELS", "LoadParams", "Metrics", "Model", "PAPER_TABLE2",
    "PIDGains", "Params", "PlantParams", "Result", "SCENARIOS", "SENSOR_PRESETS", "Scenario", "SensorParams",
    "Setup", "SimConfig", "WFCGains", "broadcast_batch", "enable_x64", "paper", "simulate", "simulate_batch",
    "use_compilation_cache",
    "simulate_jit",
]
