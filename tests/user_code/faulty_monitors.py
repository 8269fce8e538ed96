"""User monitors that misbehave, for the tests of the error barrier around user code."""

from collections import namedtuple

from rigsim.base.jit import kernel
from rigsim.simulation.controller import CompiledController, Kernels, PythonController


class RaisesMidRun(PythonController):
    """Raises at ``at`` seconds of simulated time."""

    name = "raises_mid_run"

    def __init__(self, ctx, settings):
        self.at = float(settings.get("at", 0.5))

    def correct(self, inputs, ema_inputs, u, c):
        if inputs.time_s >= self.at:
            raise ZeroDivisionError("a bug in the user's monitor")


def raising_factory(ctx, settings):
    if settings.get("fail"):
        raise KeyError("a bug in the user's factory")
    return RaisesMidRun(ctx, settings)


@kernel
def corrects_correct(data, inputs, ema_inputs, u, c):
    """A "monitor" that writes a correction: the rig loop discards it."""
    c[0] += data[0]
    if u.shape[0]:
        u[0] += data[0]


@kernel
def nothing(data, inputs, ema_inputs, u, c):
    c[0] += data[0]


@kernel
def no_log(data, row):
    pass


Data = namedtuple("Data", "size")


class Corrects(CompiledController):
    name = "corrects"
    kernels = Kernels(correct=corrects_correct, update=nothing, log=no_log)

    def __init__(self, ctx, settings):
        self.data = (1e-3,)


def corrects_factory(ctx, settings):
    return Corrects(ctx, settings)
