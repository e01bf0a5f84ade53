"""The three position controllers, each a pure ``(init, step)`` pair.

``init(gains, model, dtype) -> state`` and
``step(state, meas, ref, gains, model, dt) -> (state, u)`` where ``meas`` is
``[x1, x2, P1, P2]`` (measured position, velocity estimate, pressures), ``ref`` is
``[x1d, dx1d, ddx1d, dddx1d]`` and ``u`` the valve command before saturation [V].
"""

from typing import Callable, NamedTuple

from . import bsc, pid, wfc


class Controller(NamedTuple):
    init: Callable
    step: Callable


CONTROLLERS = {
    "pid": Controller(pid.init, pid.step),
    "bsc": Controller(bsc.init, bsc.step),
    "wfc": Controller(wfc.init, wfc.step),
}
NAMES = tuple(CONTROLLERS)
LABELS = {"pid": "PID", "bsc": "BSC", "wfc": "w/FC"}
