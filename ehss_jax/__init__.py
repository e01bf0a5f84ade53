"""ehss-jax: vectorised closed-loop simulation of electro-hydraulic servo position control.

Public surface: parameter pytrees (:mod:`ehss_jax.params`), the pure closed-loop
function :func:`simulate` and its jitted/vmapped forms, the paper's scenarios, and
the three controllers.
"""

from importlib.metadata import PackageNotFoundError, version

from . import _platform  # noqa: F401  (XLA CPU defaults: must run before JAX creates its backends)

try:
    __version__ = version("ehss-jax")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+local"


def enable_x64(on: bool = True) -> None:
    """Switch JAX's 64-bit mode; call before any array is made (float64 runs need it)."""
    import jax

    jax.config.update("jax_enable_x64", on)


from .controllers import CONTROLLERS, LABELS  # noqa: E402
from .metrics import Metrics  # noqa: E402
from .params import (  # noqa: E402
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
    paper,
)
from .scenarios import PAPER_TABLE2, SCENARIOS  # noqa: E402
from .simulate import Result, broadcast_batch, simulate, simulate_batch, simulate_jit  # noqa: E402

__all__ = [
    "BSCGains", "CONTROLLERS", "FrictionParams", "LABELS", "LoadParams", "Metrics", "Model", "PAPER_TABLE2",
    "PIDGains", "Params", "PlantParams", "Result", "SCENARIOS", "SENSOR_PRESETS", "Scenario", "SensorParams",
    "Setup", "SimConfig", "WFCGains", "broadcast_batch", "enable_x64", "paper", "simulate", "simulate_batch",
    "simulate_jit",
]
