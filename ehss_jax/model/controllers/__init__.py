"""The three position controllers, each a pure ``(init, step)`` pair.

``init(gains, model, dtype) -> state`` and
``step(state, meas, ref, gains, model, dt) -> (state, u)``, and for a controller with
adaptive estimates ``at_bound(state, gains, model) -> (4,) bool`` (estimate i at a
projection bound; None otherwise), where ``meas`` is
``[x1, x2, P1, P2]`` (measured position, velocity estimate, pressures), ``ref`` is
``[x1d, dx1d, ddx1d, dddx1d]`` and ``u`` the valve command before saturation [V].
"""

from typing import Callable, NamedTuple, Optional

from . import bsc, pid, wfc


class Controller(NamedTuple):
    init: Callable
    step: Callable
    at_bound: Optional[Callable] = None


CONTROLLERS = {
    "pid": Controller(pid.init, pid.step),
    "bsc": Controller(bsc.init, bsc.step),
    "wfc": Controller(wfc.init, wfc.step, wfc.at_bound),
}
NAMES = tuple(CONTROLLERS)
LABELS = {"pid": "PID", "bsc": "BSC", "wfc": "w/FC"}
